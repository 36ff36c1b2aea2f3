"""What happens in one synthetic log: true motion, sensor stamps, GPS, control mode and plans.

Everything here is ground truth, produced deterministically from ``LogSpec.seed``:
- Poses are in the log's odom frame (starts at the origin, yaw 0), see :mod:`.trajectory`.
- Sensor ``stamp_ns`` are header stamps (true capture times, the sample moment); ``recv_ns`` are
  bag receive times = stamp + latency + jitter, so receive order may differ from stamp order.
- The world frame is local ENU (x east, y north); ``odom_to_enu`` maps odom into it; GPS fixes are
  the ENU position plus noise, converted to WGS84 around ``origin_lat_deg/lon_deg``.
- Interventions (fleet only) replace the policy's commands by a human's for a span; while
  autonomous the policy publishes its plan: the nominal commands integrated from the current pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fleetdata.pipeline.sample_data.trajectory import (
    DEFAULT_DT_NS,
    PROFILES,
    TruePoses,
    behaviour_targets,
    integrate,
    smooth_commands,
)
from fleetdata.schemas.tables import CONTROL_AUTONOMOUS, CONTROL_MANUAL

EARTH_RADIUS_M = 6_378_137.0
PLAN_HORIZON_S = 5.0
PLAN_STEP_S = 0.1
PLAN_RATE_HZ = 5.0
CONTROL_RATE_HZ = 10.0
GPS_RATE_HZ = 5.0
GPS_SIGMA_M = 0.3


@dataclass(frozen=True)
class SensorSpec:
    """A periodic sensor: nominal rate, stamp jitter, transport latency, frame-drop probability."""

    topic: str
    rate_hz: float
    stamp_jitter_ms: float = 0.5
    latency_ms: float = 5.0
    latency_jitter_ms: float = 2.0
    drop_prob: float = 0.0


@dataclass(frozen=True)
class OdomDrift:
    """Wheel-odometry error: the reported track integrates the true commands with the forward speed
    scaled by ``1 + speed_scale``, the yaw rate by ``1 + yaw_rate_scale`` and ``yaw_rate_bias_radps``
    added, so it drifts from the truth as real dead reckoning does (error grows with distance)."""

    speed_scale: float
    yaw_rate_scale: float
    yaw_rate_bias_radps: float


@dataclass(frozen=True)
class LogSpec:
    """One log to synthesise. ``seed`` fully determines its contents. ``intervention_s``: the range
    of a human takeover's duration; ``odom_drift``: the odometry's error (None: exact odometry);
    ``gps_sigma_m``: GPS noise per axis."""

    name: str
    dataset: str
    embodiment: str
    robot_instance: str
    duration_s: float
    t0_ns: int
    camera: SensorSpec
    odom: SensorSpec
    seed: tuple[int, ...]
    gps: SensorSpec | None = None
    with_interventions: bool = False
    origin_lat_deg: float = 30.2862
    origin_lon_deg: float = -97.7394
    intervention_s: tuple[float, float] = (2.0, 4.0)
    odom_drift: OdomDrift | None = None
    gps_sigma_m: float = GPS_SIGMA_M


@dataclass(frozen=True)
class Stamps:
    stamp_ns: np.ndarray
    recv_ns: np.ndarray


@dataclass(frozen=True)
class Intervention:
    start_ns: int
    end_ns: int
    kind: str


@dataclass(frozen=True)
class Plan:
    """The policy's planned path published at ``stamp_ns``: poses in the odom frame."""

    stamp_ns: int
    t_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray


@dataclass(frozen=True)
class LogTruth:
    spec: LogSpec
    poses: TruePoses
    camera: Stamps
    dropped_frame_ns: np.ndarray
    odom: Stamps
    behaviours: list[tuple[str, float, float]]
    odom_to_enu: tuple[float, float, float]
    gps: Stamps | None = None
    gps_lat_deg: np.ndarray | None = None
    gps_lon_deg: np.ndarray | None = None
    gps_status: np.ndarray | None = None
    control: Stamps | None = None
    control_mode: np.ndarray | None = None
    control_blips_ns: list[int] = field(default_factory=list)
    interventions: list[Intervention] = field(default_factory=list)
    plans: list[Plan] = field(default_factory=list)
    odom_poses: TruePoses | None = None  # what the odometry reports, when it drifts from ``poses``

    def gps_fixes(self) -> tuple[Stamps, np.ndarray, np.ndarray, np.ndarray]:
        """(stamps, gps_lat_deg, gps_lon_deg, gps_status) of a log with GPS; ValueError without."""
        if self.gps is None or self.gps_lat_deg is None or self.gps_lon_deg is None or self.gps_status is None:
            raise ValueError(f"log {self.spec.name!r} has no GPS")
        return self.gps, self.gps_lat_deg, self.gps_lon_deg, self.gps_status

    @property
    def reported_odometry(self) -> TruePoses:
        """The track the odometry messages carry: ``poses`` itself unless the spec has drift."""
        return self.poses if self.odom_poses is None else self.odom_poses

    def enu(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Odom-frame positions to local ENU (east, north) metres."""
        theta, e0, n0 = self.odom_to_enu
        c, s = np.cos(theta), np.sin(theta)
        return e0 + c * x_m - s * y_m, n0 + s * x_m + c * y_m


def enu_to_wgs84(
    east_m: np.ndarray, north_m: np.ndarray, lat0_deg: float, lon0_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """Local tangent-plane (equirectangular) conversion; exact enough over a few km."""
    lat = lat0_deg + np.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0_deg + np.degrees(east_m / (EARTH_RADIUS_M * np.cos(np.radians(lat0_deg))))
    return lat, lon


def _sensor_stamps(rng: np.random.Generator, spec: SensorSpec, t0_ns: int, t_end_ns: int) -> tuple[Stamps, np.ndarray]:
    """Periodic stamps with jitter, drops and latency; returns (kept stamps, dropped stamps)."""
    period_ns = 1e9 / spec.rate_hz
    # Half a period of margin at both ends keeps jittered stamps inside the true trajectory.
    n = int((t_end_ns - t0_ns) // period_ns)
    # Offsets from t0 in float, then integer ns: float64 cannot hold epoch nanoseconds exactly.
    offset = period_ns / 2 + np.arange(n) * period_ns
    jitter = np.clip(rng.normal(0.0, spec.stamp_jitter_ms * 1e6, n), -0.3 * period_ns, 0.3 * period_ns)
    stamp = t0_ns + np.round(offset + jitter).astype(np.int64)
    keep = rng.random(n) >= spec.drop_prob
    latency = spec.latency_ms * 1e6 + np.abs(rng.normal(0.0, spec.latency_jitter_ms * 1e6, n))
    # One publisher's messages arrive in order, so receive times never go backwards per topic.
    recv = np.maximum.accumulate(stamp + np.round(latency).astype(np.int64))
    return Stamps(stamp[keep], recv[keep]), stamp[~keep]


def _interventions(
    rng: np.random.Generator, duration_s: float, length_s: tuple[float, float]
) -> list[tuple[float, float, str]]:
    """Human takeovers (start_s, end_s, kind) lasting ``length_s`` (min, max), at least 4 s of
    autonomy before and 5 s after each."""
    spans = []
    t = rng.uniform(5.0, 9.0)
    while t + length_s[1] + 5.0 < duration_s:
        length = rng.uniform(*length_s)
        spans.append((t, t + length, str(rng.choice(["swerve_left", "swerve_right", "stop"]))))
        t += length + rng.uniform(9.0, 16.0)
    return spans


def _human_targets(kind: str, n: int, dt_s: float, cruise_mps: float, max_w: float) -> tuple[np.ndarray, np.ndarray]:
    tt = np.arange(n) * dt_s
    if kind == "stop":
        return np.zeros(n), np.zeros(n)
    sign = 1.0 if kind == "swerve_left" else -1.0
    return np.full(n, 0.6 * cruise_mps), sign * 0.6 * max_w * np.sin(2 * np.pi * tt / (n * dt_s))


def synthesize_log(spec: LogSpec) -> LogTruth:
    """Ground truth for one log (no pixels: rendering happens in the writers)."""
    rng = np.random.default_rng(list(spec.seed))
    profile = PROFILES[spec.embodiment]
    dt_ns = DEFAULT_DT_NS
    dt_s = dt_ns * 1e-9
    # Extra horizon after the log end so plans near the end have nominal commands to follow.
    v_nom, w_nom, behaviours = behaviour_targets(rng, profile, spec.duration_s + PLAN_HORIZON_S, dt_ns)
    v_exec, w_exec = v_nom.copy(), w_nom.copy()
    interventions: list[Intervention] = []
    if spec.with_interventions:
        for start_s, end_s, kind in _interventions(rng, spec.duration_s, spec.intervention_s):
            i, j = int(round(start_s / dt_s)), int(round(end_s / dt_s))
            v_exec[i:j], w_exec[i:j] = _human_targets(kind, j - i, dt_s, profile.cruise_mps, profile.max_yaw_rate_radps)
            interventions.append(Intervention(spec.t0_ns + i * dt_ns, spec.t0_ns + j * dt_ns, kind))
    n = int(round(spec.duration_s / dt_s)) + 1
    cmd = smooth_commands(v_exec[:n], w_exec[:n], profile, spec.t0_ns, dt_ns)
    poses = integrate(cmd)
    odom_poses = None
    if spec.odom_drift is not None:
        d = spec.odom_drift
        odom_poses = integrate(
            replace(
                cmd,
                v_mps=cmd.v_mps * (1 + d.speed_scale),
                w_radps=cmd.w_radps * (1 + d.yaw_rate_scale) + d.yaw_rate_bias_radps,
            )
        )
    camera, dropped = _sensor_stamps(rng, spec.camera, spec.t0_ns, poses.t_end_ns)
    odom, _ = _sensor_stamps(rng, spec.odom, spec.t0_ns, poses.t_end_ns)
    odom_to_enu = (float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-500, 500)), float(rng.uniform(-500, 500)))
    truth: dict[str, Any] = dict(
        spec=spec,
        poses=poses,
        camera=camera,
        dropped_frame_ns=dropped,
        odom=odom,
        behaviours=behaviours,
        odom_to_enu=odom_to_enu,
        odom_poses=odom_poses,
    )
    if spec.gps is not None:
        truth.update(_gps(rng, spec, poses, odom_to_enu))
    if spec.with_interventions:
        truth.update(_control_and_plans(rng, spec, poses, cmd, v_nom, w_nom, interventions, profile))
    return LogTruth(**truth)


def _gps(rng: np.random.Generator, spec: LogSpec, poses: TruePoses, odom_to_enu) -> dict:
    assert spec.gps is not None  # called for specs with GPS only
    stamps, _ = _sensor_stamps(rng, spec.gps, spec.t0_ns, poses.t_end_ns)
    x, y, _ = poses.at(stamps.stamp_ns)
    theta, e0, n0 = odom_to_enu
    east = e0 + np.cos(theta) * x - np.sin(theta) * y + rng.normal(0, spec.gps_sigma_m, len(x))
    north = n0 + np.sin(theta) * x + np.cos(theta) * y + rng.normal(0, spec.gps_sigma_m, len(x))
    lat, lon = enu_to_wgs84(east, north, spec.origin_lat_deg, spec.origin_lon_deg)
    # NavSatStatus: 0 = STATUS_FIX, -1 = STATUS_NO_FIX; one short outage, as under trees or bridges.
    status = np.zeros(len(x), dtype=np.int8)
    if len(x) > 40:
        k = int(rng.integers(10, len(x) - 20))
        status[k : k + int(GPS_RATE_HZ * 2)] = -1
    return dict(gps=stamps, gps_lat_deg=lat, gps_lon_deg=lon, gps_status=status)


def _control_and_plans(
    rng, spec: LogSpec, poses: TruePoses, cmd, v_nom, w_nom, interventions: list[Intervention], profile
) -> dict:
    period_ns = int(1e9 / CONTROL_RATE_HZ)
    stamps_ns = spec.t0_ns + 1_000_000 + np.arange(int((poses.t_end_ns - spec.t0_ns - 2e6) // period_ns)) * period_ns
    mode = np.full(len(stamps_ns), CONTROL_AUTONOMOUS, dtype=np.int8)
    for iv in interventions:
        mode[(stamps_ns >= iv.start_ns) & (stamps_ns < iv.end_ns)] = CONTROL_MANUAL
    # A single-message glitch to manual that a debouncer must ignore.
    blips: list[int] = []
    autonomous_idx = np.flatnonzero(mode == CONTROL_AUTONOMOUS)
    if len(autonomous_idx) > 50:
        k = int(rng.choice(autonomous_idx[20:-20]))
        if mode[k - 1] == mode[k + 1] == CONTROL_AUTONOMOUS:
            mode[k] = CONTROL_MANUAL
            blips.append(int(stamps_ns[k]))
    recv = stamps_ns + np.round(2e6 + np.abs(rng.normal(0, 1e6, len(stamps_ns)))).astype(np.int64)
    plans = _plans(spec, poses, cmd, v_nom, w_nom, interventions, profile)
    return dict(
        control=Stamps(stamps_ns, recv),
        control_mode=mode,
        control_blips_ns=blips,
        interventions=interventions,
        plans=plans,
    )


def _plans(spec: LogSpec, poses: TruePoses, cmd, v_nom, w_nom, interventions, profile) -> list[Plan]:
    """While autonomous, every 200 ms: nominal commands integrated from the current true state
    (the rate limiter continues from the previous command, exactly as the executed one does)."""
    dt_ns = poses.dt_ns
    steps = int(round(PLAN_HORIZON_S * 1e9 / dt_ns))
    stride = int(round(PLAN_STEP_S * 1e9 / dt_ns))
    every = int(round(1e9 / PLAN_RATE_HZ / dt_ns))
    plans = []
    for k in range(every, len(poses.x_m) - 1, every):
        t_ns = poses.t0_ns + k * dt_ns
        if any(iv.start_ns <= t_ns < iv.end_ns for iv in interventions):
            continue
        plan_cmd = smooth_commands(
            v_nom[k : k + steps + 1],
            w_nom[k : k + steps + 1],
            profile,
            t_ns,
            dt_ns,
            v0_mps=float(cmd.v_mps[k - 1]),
            w0_radps=float(cmd.w_radps[k - 1]),
        )
        p = integrate(plan_cmd, poses.x_m[k], poses.y_m[k], poses.yaw_rad[k])
        plans.append(Plan(t_ns, p.t_ns[::stride], p.x_m[::stride], p.y_m[::stride], p.yaw_rad[::stride]))
    return plans
