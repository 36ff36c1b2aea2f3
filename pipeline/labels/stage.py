"""Labels stage: one episode's 20 Hz timeline -> raw training samples and a stats partial.

Inputs: the episode's ``episodes`` row (dict) and its ``timeline`` table (ticks 0..n-1 on the
exact 50 ms grid; x_m, y_m, yaw_rad in the odom frame; lat/lon WGS84, null without a fix).
Output (:class:`LabelResult`): a ``RAW_SAMPLES`` table (SAMPLES without the normalisation
fields, which :func:`fleetdata.pipeline.normalize.normalize_samples` adds once the dataset scale is known),
a :class:`~fleetdata.pipeline.normalize.StatsPartial` over its trajectory targets, and the episode's problems.

Context: ``context_stride`` s (ticks, >= 1; the dataset's ``DatasetDef.context_stride``) spaces the
11 context frames of target t at ticks t-10·s, t-9·s, …, t (s = 1: 0.5 s at 20 Hz; a slow camera
takes a larger s, so the frames are distinct images rather than repeats of one).

Sample at tick t (frames REP-103: x forward, y left, θ counter-clockwise):
- exists iff every tick t-10·s..t is ``valid`` (the ticks between context frames too: the poses
  and frames of the whole span are trustworthy) and the horizon's last tick t+80 is inside the
  episode;
- ``traj_m``: for k = 1..20 and tick u = t+4k (t+0.2 … t+4.0 s): (dx, dy) = R(-yaw_t)(p_u - p_t),
  dθ = yaw_u - yaw_t on the continuous heading (yaw is re-unwrapped here, so wrapped input works);
- ``vo``: for consecutive context ticks a = t-(10-k)·s, b = a+s (k = 0..9): R(-yaw_a)(p_b - p_a),
  yaw_b - yaw_a (robot frame at the earlier one);
- ``context_stride`` = s; ``context_distinct_frames``: how many distinct source frames (timeline
  ``frame_index``) the 11 context ticks point at (11 for a 20 Hz camera at s = 1; a 15 Hz camera
  repeats some at s = 1); ``camera_rate_hz`` / ``odom_rate_hz``: the episode's measured source rates
  (a 2 Hz source's waypoints are interpolated between poses 0.5 s apart: training code can filter
  or weight by them);
- ``goal_xy_m``: the position at tick g = min(t + goal_horizon, last tick), in the robot frame at
  t. With GPS (``goal_source = "gps"``) it is the GPS fix at g, brought into odom by a local
  least-squares rigid fit of GPS (ENU) onto odometry (:mod:`fleetdata.pipeline.labels.geo`) over the ticks with a fix
  in a window of ``gps_window_s`` centred between t and g (odometry drifts, so one fit per episode
  fails on long logs), used only when that fit is well-conditioned and consistent and the fix at g
  exists; ``goal_fit_rms_m`` is that fit's residual RMS. Otherwise the odometry pose at g
  ("odometry", ``goal_fit_rms_m`` null). An episode with GPS whose fits are usable for less than
  ``gps_min_goal_share`` of its goals with a fix gets a ``gps_unusable`` problem (a quarantine row;
  nothing is dropped, those goals are odometry goals);
- flags: ``stationary`` (every waypoint within ``stationary_extent_m`` of the start and within
  ``stationary_yaw_rad`` of its heading),
  ``near_intervention`` (a human takeover, a manual run of at least ``min_intervention_s`` after a
  non-manual tick (:mod:`fleetdata.schemas.interventions`), starts in [t, t+4 s]; shorter manual blips are
  glitches), ``reversing`` (some 0.2 s waypoint interval
  of the horizon moves backwards by more than ``reverse_step_m``).
Stops and yielding stay (flagged); reversing targets are dropped and counted, or with
``keep_reversing`` kept flagged but left out of the statistics.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa

from fleetdata.pipeline.labels.geo import fit_rigid_2d_windows, wgs84_to_enu
from fleetdata.pipeline.normalize import RAW_SAMPLES, NormalizeConfig, StatsPartial, stats_partial
from fleetdata.schemas.interventions import MIN_TAKEOVER_S, takeover_runs
from fleetdata.schemas.problems import Problem
from fleetdata.schemas.tables import (
    CONTEXT_TICKS,
    HORIZON_TICKS,
    HORIZON_WAYPOINTS,
    TICK_HZ,
    TICK_NS,
    WAYPOINT_STRIDE_TICKS,
)
from fleetdata.schemas.trajectory import in_robot_frame, relative_poses

STAGE_VERSION = "4"  # 2: context_stride, context_distinct_frames; 3: local GPS fits, goal_fit_rms_m;
# 4: the source camera and pose rates
_ROW_FIELDS = (
    "episode_id",
    "dataset",
    "dataset_id",
    "embodiment_id",
    "robot_instance",
    "split",
    "camera_rate_hz",
    "odom_rate_hz",
)


@dataclass(frozen=True)
class LabelConfig:
    """Label parameters (SI units as named). ``goal_horizon_s``: how far ahead the goal lies,
    clamped to the episode's last tick. A GPS goal needs a fit over the ``gps_window_s`` around it
    with at least ``gps_min_ticks`` ticks with a fix, well-conditioned (``gps_min_spread_m``) and
    consistent (``gps_max_rms_m``); ``gps_min_goal_share``: below this share of GPS goals among the
    goals with a fix, the episode's GPS is reported ``gps_unusable``."""

    goal_horizon_s: float = 8.0
    stationary_extent_m: float = 0.2
    stationary_yaw_rad: float = 0.2
    reverse_step_m: float = 0.02  # backwards per 0.2 s, i.e. 0.1 m/s
    min_intervention_s: float = MIN_TAKEOVER_S
    keep_reversing: bool = False
    gps_window_s: float = 20.0  # wheel odometry drifts a few percent: well under 1 m over 20 s
    gps_min_ticks: int = 40
    gps_min_spread_m: float = 2.0  # the rotation is unobservable on a smaller track
    gps_max_rms_m: float = 2.0  # larger residuals mean GPS and odometry disagree (drift, multipath)
    gps_min_goal_share: float = 0.5


@dataclass(frozen=True)
class GoalLabels:
    """Goals of an episode's samples: ``xy_m`` (m, 2) in the robot frame at t, ``gps`` (m,) whether
    each came from GPS, ``fit_rms_m`` (m,) the residual of its window's fit (NaN without a fit),
    ``with_fix`` (m,) whether a fix exists at its tick, ``has_gps``: the episode has enough fixes."""

    xy_m: np.ndarray
    gps: np.ndarray
    fit_rms_m: np.ndarray
    with_fix: np.ndarray
    has_gps: bool


@dataclass(frozen=True)
class LabelResult:
    samples: pa.Table  # RAW_SAMPLES
    partial: StatsPartial
    goals: GoalLabels  # over every eligible tick (reversing ones included)
    problems: list[Problem]


def _relative(x, y, yaw, a, b) -> np.ndarray:
    """Poses at ticks ``b`` in the robot frames at ticks ``a`` (index arrays of one shape): (..., 3)."""
    return relative_poses(x[a], y[a], yaw[a], x[b], y[b], yaw[b])


def _eligible_ticks(valid: np.ndarray, stride: int) -> np.ndarray:
    """Ticks t with ticks t-10·stride..t all valid and t+80 inside the episode."""
    span = CONTEXT_TICKS * stride
    bad = np.concatenate([[0], np.cumsum(~valid)])  # bad[i]: invalid ticks before i
    t = np.arange(span, len(valid) - HORIZON_TICKS)
    return t[bad[t + 1] - bad[t - span] == 0]


def _context_ticks(t: np.ndarray, stride: int) -> np.ndarray:
    """The 11 context ticks t-10·stride, …, t of each target tick t, ascending: (m, 11)."""
    return t[:, None] - stride * np.arange(CONTEXT_TICKS, -1, -1)


def _distinct_frames(frame_index: np.ndarray, context: np.ndarray) -> np.ndarray:
    """Per row of ``context`` (tick indices), how many distinct ``frame_index`` values it points at."""
    idx = np.sort(frame_index[context], axis=1)
    return 1 + (np.diff(idx, axis=1) != 0).sum(axis=1)


def _near_intervention(mode: np.ndarray, t: np.ndarray, cfg: LabelConfig) -> np.ndarray:
    """Whether a takeover (:mod:`fleetdata.schemas.interventions`, at least ``min_intervention_s``) starts in
    ticks [t, t+80]."""
    starts, _ = takeover_runs(mode, cfg.min_intervention_s)
    before = np.zeros(len(mode) + 1, np.int64)
    before[starts + 1] = 1
    before = np.cumsum(before)  # before[i]: takeovers starting before tick i
    return before[t + HORIZON_TICKS + 1] - before[t] > 0


def _goals(x, y, yaw, lat, lon, t: np.ndarray, cfg: LabelConfig) -> GoalLabels:
    """Goal of each target tick t (see the module docstring)."""
    n = len(x)
    g = np.minimum(t + int(round(cfg.goal_horizon_s * TICK_HZ)), n - 1)
    goal = _relative(x, y, yaw, t, g)[:, :2]
    fix = ~(np.isnan(lat) | np.isnan(lon))
    if fix.sum() < cfg.gps_min_ticks:
        return GoalLabels(goal, np.zeros(len(t), bool), np.full(len(t), np.nan), fix[g], False)
    k0 = int(np.flatnonzero(fix)[0])
    east, north = wgs84_to_enu(lat, lon, lat[k0], lon[k0])
    half = int(round(cfg.gps_window_s * TICK_HZ / 2))
    centre = (t + g) // 2
    fits, count = fit_rigid_2d_windows(
        x, y, east, north, fix, np.maximum(centre - half, 0), np.minimum(centre + half + 1, n)
    )
    enough = count >= cfg.gps_min_ticks
    gps = fix[g] & enough & (fits.spread_m >= cfg.gps_min_spread_m) & (fits.rms_m <= cfg.gps_max_rms_m)
    if gps.any():
        # The GPS goal goes ENU -> odom through its window's fit; the robot's own pose stays
        # odometry, so only one noisy fix enters each goal.
        gx, gy = fits.invert(east[g], north[g])
        goal[gps] = np.stack(in_robot_frame(x[t[gps]], y[t[gps]], yaw[t[gps]], gx[gps], gy[gps]), axis=1)
    return GoalLabels(goal, gps, np.where(enough, fits.rms_m, np.nan), fix[g], True)


def _gps_problems(goals: GoalLabels, t_ns: np.ndarray, cfg: LabelConfig, ep_id: str) -> list[Problem]:
    """``gps_unusable`` when an episode with GPS gets GPS goals for too few of its goals with a fix."""
    with_fix = int(goals.with_fix.sum())
    if not goals.has_gps or with_fix == 0 or goals.gps.sum() >= cfg.gps_min_goal_share * with_fix:
        return []
    finite = goals.fit_rms_m[np.isfinite(goals.fit_rms_m)]
    residual = f"median window fit RMS {np.median(finite):.2f} m" if len(finite) else "no window could be fitted"
    return [
        Problem(
            "gps_unusable",
            f"{ep_id}: GPS goals for {int(goals.gps.sum())} of {with_fix} goals with a fix "
            f"({residual}; limits: RMS <= {cfg.gps_max_rms_m} m, spread >= {cfg.gps_min_spread_m} m over "
            f"{cfg.gps_window_s} s windows); the others are odometry goals",
            int(t_ns[0]),
            int(t_ns[-1]),
        )
    ]


def _hash_inputs(row: dict, timeline: pa.Table, cfg: LabelConfig, context_stride: int) -> str:
    """Content hash of everything the labels of an episode depend on."""
    h = hashlib.sha256(f"labels:{STAGE_VERSION}\0".encode())
    h.update(
        json.dumps(
            {"cfg": asdict(cfg), "context_stride": context_stride, "row": {k: row[k] for k in _ROW_FIELDS}},
            sort_keys=True,
        ).encode()
    )
    for name in ("t_ns", "x_m", "y_m", "yaw_rad", "lat_deg", "lon_deg", "control_mode", "frame_index", "valid"):
        col = timeline.column(name).combine_chunks()
        h.update(name.encode() + np.ascontiguousarray(col.to_numpy(zero_copy_only=False)).tobytes())
        h.update(col.is_null().to_numpy(zero_copy_only=False).tobytes())
    return h.hexdigest()


def _floats(timeline: pa.Table, name: str) -> np.ndarray:
    """A float column as float64 with NaN where null."""
    return timeline.column(name).to_numpy().astype(np.float64)


def _vectors(a: np.ndarray) -> pa.FixedSizeListArray:
    """(m, k, d) float -> fixed-size list<float32, k·d> rows."""
    return pa.FixedSizeListArray.from_arrays(pa.array(a.astype(np.float32).reshape(-1)), a.shape[1] * a.shape[2])


def label_episode(
    episode_row: dict,
    timeline: pa.Table,
    cfg: LabelConfig = LabelConfig(),
    stats_cfg: NormalizeConfig = NormalizeConfig(),
    context_stride: int = 1,
) -> LabelResult:
    """Raw samples and stats partial of one episode; see the module docstring for every label.
    ``context_stride``: ticks between context frames, the episode's dataset's ``context_stride``."""
    if context_stride < 1:
        raise ValueError(f"context_stride must be >= 1, got {context_stride}")
    ep_id = episode_row["episode_id"]
    t_ns = timeline.column("t_ns").to_numpy()
    n = timeline.num_rows
    ticks = timeline.column("tick").to_numpy()
    if (
        timeline.column("episode_id").unique().to_pylist() not in ([ep_id], [])
        or not np.array_equal(ticks, np.arange(n))
        or np.any(np.diff(t_ns) != TICK_NS)
    ):
        raise ValueError(f"timeline of {ep_id} is not that episode's exact 20 Hz grid of ticks 0..n-1")
    x, y = _floats(timeline, "x_m"), _floats(timeline, "y_m")
    yaw = np.unwrap(_floats(timeline, "yaw_rad"))

    t = _eligible_ticks(timeline.column("valid").to_numpy(), context_stride)
    ks = WAYPOINT_STRIDE_TICKS * np.arange(1, HORIZON_WAYPOINTS + 1)
    traj = _relative(x, y, yaw, t[:, None], t[:, None] + ks)  # (m, 20, 3)
    steps = _relative(x, y, yaw, t[:, None] + ks - WAYPOINT_STRIDE_TICKS, t[:, None] + ks)  # each 0.2 s interval
    reversing = np.any(steps[:, :, 0] < -cfg.reverse_step_m, axis=1)
    context = _context_ticks(t, context_stride)
    vo = _relative(x, y, yaw, context[:, :-1], context[:, 1:])  # (m, 10, 3)
    distinct = _distinct_frames(timeline.column("frame_index").to_numpy(), context)
    goals = _goals(x, y, yaw, _floats(timeline, "lat_deg"), _floats(timeline, "lon_deg"), t, cfg)
    gps = goals.gps
    stationary = (np.hypot(traj[:, :, 0], traj[:, :, 1]).max(axis=1) < cfg.stationary_extent_m) & (
        np.abs(traj[:, :, 2]).max(axis=1) < cfg.stationary_yaw_rad
    )
    near = _near_intervention(timeline.column("control_mode").to_numpy(), t, cfg)

    keep = np.ones(len(t), bool) if cfg.keep_reversing else ~reversing
    m = int(keep.sum())
    samples = (
        pa.table(
            {
                "episode_id": [ep_id] * m,
                "tick": t[keep].astype(np.int32),
                "t_ns": t_ns[t[keep]],
                "dataset_id": np.full(m, episode_row["dataset_id"], np.int16),
                "embodiment_id": np.full(m, episode_row["embodiment_id"], np.int16),
                "robot_instance": [episode_row["robot_instance"]] * m,
                "split": [episode_row["split"]] * m,
                "traj_m": _vectors(traj[keep]),
                "vo": _vectors(vo[keep]),
                "context_stride": np.full(m, context_stride, np.int16),
                "context_distinct_frames": distinct[keep].astype(np.int16),
                "camera_rate_hz": np.full(m, episode_row["camera_rate_hz"], np.float32),
                "odom_rate_hz": np.full(m, episode_row["odom_rate_hz"], np.float32),
                "goal_xy_m": _vectors(goals.xy_m[keep][:, None]),
                "goal_source": np.where(gps[keep], "gps", "odometry").tolist(),
                "goal_fit_rms_m": pa.array(goals.fit_rms_m[keep], pa.float32(), mask=~gps[keep]),
                "stationary": stationary[keep],
                "reversing": reversing[keep],
                "near_intervention": near[keep],
                "anchor_id": pa.nulls(m, pa.int16()),
            }
        )
        .select(RAW_SAMPLES.names)
        .cast(RAW_SAMPLES)
    )

    target = keep & ~reversing  # reversing never enters the statistics or the scale
    counts = {
        "ticks": n,
        "eligible": len(t),
        "samples": m,
        "targets": int(target.sum()),
        "reversing": int(reversing.sum()),
        "stationary": int(stationary[keep].sum()),
        "near_intervention": int(near[keep].sum()),
        "goal_gps": int(gps[keep].sum()),
        "goal_with_fix": int(goals.with_fix[keep].sum()),
    }
    partial = stats_partial(
        traj[target].astype(np.float32).reshape(-1, HORIZON_WAYPOINTS * 3),
        episode_row["dataset"],
        episode_row["dataset_id"],
        [(ep_id, _hash_inputs(episode_row, timeline, cfg, context_stride))],
        counts,
        stats_cfg,
    )
    return LabelResult(samples, partial, goals, _gps_problems(goals, t_ns[t], cfg, ep_id))
