"""Canonical 20 Hz episode timelines from one log's raw streams (sync, resample, segment).

Input: a :class:`~fleetdata.pipeline.ingest.raw.RawLog`. Output: :class:`EpisodeTimeline` spans on an exact
tick grid (``t_ns = t_start_ns + tick * 50 ms``) plus :class:`Problem` rows for everything cut.

Rules (see DESIGN "Time is explicit"):
- Poses are interpolated at tick times: linear position, yaw unwrapped then linear (= shortest arc
  between samples closer than π); ticks lie inside odometry coverage, never extrapolated.
- Non-finite odometry is dropped (``nan_pose``); duplicated stamps are dropped and stamps that go
  backwards by less than ``max_reorder_ns`` are re-sorted (``stamp_order``); a larger backward step
  is a ``clock_jump``; an odometry gap longer than the gap limit splits (``odom_gap``); a
  displacement faster than the embodiment allows splits (``teleport``). The gap limit honours the
  source's pose period: ``max(max_odom_gap_ns, odom_gap_periods x the log's median odometry
  period)``, so 2 Hz poses (NAVSIM) are not split at every sample while one missing sample still
  splits; for odometry at 6 Hz or faster it is ``max_odom_gap_ns`` (250 ms) as before.
- The grid of a camera at ``phase_align_min_hz`` or faster is phase-aligned to the camera clock:
  of the phases that put a tick on some frame, the one with the smallest median |frame_offset|
  over the span (ties: the earliest), so ticks sit on frames rather than up to half a frame
  period off them. A slower camera's grid starts where the span does (its frames repeat anyway).
- Each tick points at its nearest camera frame if within ``frame_tolerance_ns`` (default: half
  the source frame period plus 3 sigma of its stamp jitter); up to ``max_missing_ticks``
  consecutive ticks without a frame stay in the episode as invalid ticks, a longer gap splits it (``camera_gap``).
- Spans shorter than ``min_ticks`` (context + horizon) are dropped (``too_short``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleetdata.pipeline.ingest.raw import RawLog
from fleetdata.schemas.problems import Problem
from fleetdata.schemas.tables import CONTROL_UNKNOWN, TICK_NS

NS = 1_000_000_000


@dataclass(frozen=True)
class TimelineConfig:
    tick_ns: int = TICK_NS
    frame_tolerance_ns: int | None = None
    max_missing_ticks: int = 2
    max_odom_gap_ns: int = 250_000_000
    odom_gap_periods: float = 1.5  # gap limit in the log's own odometry periods, when that is longer
    max_reorder_ns: int = 1 * NS
    min_ticks: int = 90  # 10 context ticks + 4 s horizon at 20 Hz
    teleport_margin: float = 1.5
    gps_max_gap_ns: int = 1 * NS
    phase_align_min_hz: float = 19.0  # a 20 Hz camera measures a little off 20 Hz
    phase_candidates: int = 256  # frames whose phase is tried, evenly spread over the span
    phase_probe_ticks: int = 2048  # ticks the median is taken over, evenly spread


@dataclass(frozen=True)
class EpisodeTimeline:
    """One contiguous span. Arrays have one entry per tick."""

    segment_index: int
    t_start_ns: int
    t_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    v_mps: np.ndarray
    w_radps: np.ndarray
    lat_deg: np.ndarray  # NaN where no fix
    lon_deg: np.ndarray
    control_mode: np.ndarray
    frame_index: np.ndarray  # -1 where no frame within tolerance
    frame_offset_ns: np.ndarray
    valid: np.ndarray

    @property
    def n_ticks(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class TimelineResult:
    episodes: list[EpisodeTimeline]
    problems: list[Problem]
    frame_tolerance_ns: int
    camera_rate_hz: float
    odom_rate_hz: float


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index runs where mask is True."""
    if not len(mask):
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def _median_rate_hz(stamp_ns: np.ndarray) -> float:
    d = np.diff(np.sort(stamp_ns))
    d = d[d > 0]
    return float(NS / np.median(d)) if len(d) else 0.0


def _default_tolerance_ns(frame_stamps_ns: np.ndarray, cfg: TimelineConfig) -> int:
    """Half the source frame period plus 3 sigma of the measured stamp jitter (robust MAD), so a
    periodic camera slower than 20 Hz gives every tick a frame despite jitter."""
    d = np.diff(frame_stamps_ns)
    d = d[d > 0]
    if not len(d):
        return cfg.tick_ns // 2
    period = float(np.median(d))
    jitter = 1.4826 * float(np.median(np.abs(d - period))) / np.sqrt(2)
    return int(period / 2 + 3 * jitter)


def odom_gap_limit_ns(stamp_ns: np.ndarray, cfg: TimelineConfig) -> int:
    """The longest odometry gap kept in one run: ``cfg.max_odom_gap_ns``, or ``cfg.odom_gap_periods``
    median periods of these stamps when that is longer (a slow pose source such as 2 Hz NAVSIM)."""
    d = np.diff(np.sort(stamp_ns))
    d = d[d > 0]
    period = float(np.median(d)) if len(d) else 0.0
    return max(cfg.max_odom_gap_ns, int(cfg.odom_gap_periods * period))


def _clean_odometry(
    raw: RawLog, cfg: TimelineConfig, max_speed: float, max_yaw_rate: float
) -> tuple[list[np.ndarray], list[Problem]]:
    """Index arrays (into raw.odom, stamp-ordered) of usable odometry runs, and the problems found."""
    o = raw.odom
    max_gap_ns = odom_gap_limit_ns(o.stamp_ns, cfg)
    problems: list[Problem] = []
    values = np.stack([o.x_m, o.y_m, o.yaw_rad, o.v_mps, o.w_radps])
    finite = np.all(np.isfinite(values), axis=0)
    for a, b in _runs(~finite):
        problems.append(
            Problem(
                "nan_pose",
                f"{raw.source}: {b - a} odometry message(s) with non-finite values",
                int(o.stamp_ns[a]),
                int(o.stamp_ns[b - 1]),
            )
        )
    idx = np.flatnonzero(finite)
    # Split file-order odometry where the clock jumps backwards by more than a reorder window.
    stamps = o.stamp_ns[idx]
    back = np.flatnonzero(np.diff(stamps) < -cfg.max_reorder_ns) + 1
    for k in back:
        problems.append(
            Problem(
                "clock_jump",
                f"{raw.source}: odometry stamp jumps back {(stamps[k - 1] - stamps[k]) / NS:.3f} s",
                int(stamps[k]),
                int(stamps[k - 1]),
            )
        )
    pieces = np.split(idx, back)
    runs: list[np.ndarray] = []
    for piece in pieces:
        st = o.stamp_ns[piece]
        n_back = int(np.sum(np.diff(st) < 0))
        order = piece[np.argsort(st, kind="stable")]
        st = o.stamp_ns[order]
        dup = np.zeros(len(st), bool)  # also right for an empty piece (all odometry non-finite)
        dup[1:] = np.diff(st) == 0
        if n_back:
            problems.append(
                Problem(
                    "stamp_order",
                    f"{raw.source}: {n_back} odometry message(s) out of stamp order, re-sorted",
                    int(st[0]),
                    int(st[-1]),
                )
            )
        if dup.any():
            problems.append(
                Problem(
                    "stamp_order",
                    f"{raw.source}: {int(dup.sum())} duplicated odometry stamp(s), dropped",
                    int(st[dup][0]),
                    int(st[dup][-1]),
                )
            )
        order = order[~dup]
        st = o.stamp_ns[order]
        if len(order) < 2:
            continue
        dt = np.diff(st)
        dist = np.hypot(np.diff(o.x_m[order]), np.diff(o.y_m[order]))
        dyaw = np.abs(np.angle(np.exp(1j * np.diff(o.yaw_rad[order]))))
        speed = dist / (dt / NS)
        yaw_rate = dyaw / (dt / NS)
        # Margin for noise: a few cm of jitter over a 10 ms step is not a teleport.
        teleport = (speed > max_speed * cfg.teleport_margin + 0.05 / (dt / NS)) | (
            yaw_rate > max_yaw_rate * cfg.teleport_margin + 0.05 / (dt / NS)
        )
        gap = dt > max_gap_ns
        for k in np.flatnonzero(teleport):
            problems.append(
                Problem(
                    "teleport",
                    f"{raw.source}: odometry jumps {dist[k]:.2f} m / "
                    f"{np.degrees(dyaw[k]):.1f} deg in {dt[k] / 1e6:.1f} ms",
                    int(st[k]),
                    int(st[k + 1]),
                )
            )
        for k in np.flatnonzero(gap & ~teleport):
            problems.append(
                Problem("odom_gap", f"{raw.source}: no odometry for {dt[k] / NS:.3f} s", int(st[k]), int(st[k + 1]))
            )
        cuts = np.flatnonzero(teleport | gap) + 1
        runs.extend(r for r in np.split(order, cuts) if len(r) >= 2)
    return runs, problems


def _interp_yaw(t: np.ndarray, st: np.ndarray, yaw_wrapped: np.ndarray) -> np.ndarray:
    return np.interp(t, st, np.unwrap(yaw_wrapped))


def _nearest(f_st: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index into sorted ``f_st`` (at least one stamp) of the stamp nearest each time ``t``."""
    if len(f_st) == 1:
        return np.zeros(len(t), np.int64)
    j = np.clip(np.searchsorted(f_st, t), 1, len(f_st) - 1)
    return np.where(np.abs(f_st[j - 1] - t) <= np.abs(f_st[j] - t), j - 1, j)


def _grid(start_ns: int, end_ns: int, f_st: np.ndarray, phase_aligned: bool, cfg: TimelineConfig) -> np.ndarray:
    """Tick times in [start_ns, end_ns], ``cfg.tick_ns`` apart, phase-aligned to the frames when asked."""
    phase = _frame_phase(start_ns, end_ns, f_st, cfg) if phase_aligned else 0
    return start_ns + phase + cfg.tick_ns * np.arange((end_ns - start_ns - phase) // cfg.tick_ns + 1, dtype=np.int64)


def _frame_phase(start_ns: int, end_ns: int, f_st: np.ndarray, cfg: TimelineConfig) -> int:
    """Offset in [0, tick_ns) of the grid from ``start_ns`` that minimises the median |frame offset|
    (0 for a span under two ticks or without frames)."""
    n = (end_ns - start_ns) // cfg.tick_ns + 1
    inside = f_st[(f_st >= start_ns) & (f_st <= end_ns)]
    if n < 2 or not len(inside):
        return 0
    picks = inside[np.unique(np.linspace(0, len(inside) - 1, cfg.phase_candidates).astype(np.int64))]
    phases = np.unique((picks - start_ns) % cfg.tick_ns)
    probe = np.unique(np.linspace(0, n - 2, cfg.phase_probe_ticks).astype(np.int64))  # n - 1 ticks fit every phase
    t = start_ns + phases[:, None] + cfg.tick_ns * probe[None, :]
    off = np.abs(f_st[_nearest(f_st, t.ravel())].reshape(t.shape) - t)
    return int(phases[np.argmin(np.median(off, axis=1))])  # argmin: the first (earliest) of equal medians


def build_timelines(
    raw: RawLog, max_speed_mps: float, max_yaw_rate_radps: float, cfg: TimelineConfig = TimelineConfig()
) -> TimelineResult:
    """Cut a log into episodes on the exact tick grid; see the module docstring for the rules."""
    problems = list(raw.problems)
    runs, odom_problems = _clean_odometry(raw, cfg, max_speed_mps, max_yaw_rate_radps)
    problems += odom_problems
    f_order = np.argsort(raw.frames.stamp_ns, kind="stable")
    f_st = raw.frames.stamp_ns[f_order]
    f_dup = np.concatenate([[False], np.diff(f_st) == 0]) if len(f_st) else np.zeros(0, bool)
    if f_dup.any():
        problems.append(
            Problem(
                "stamp_order",
                f"{raw.source}: {int(f_dup.sum())} duplicated frame stamp(s), dropped",
                int(f_st[f_dup][0]),
                int(f_st[f_dup][-1]),
            )
        )
    f_order, f_st = f_order[~f_dup], f_st[~f_dup]
    cam_hz = _median_rate_hz(f_st)
    odom_hz = _median_rate_hz(raw.odom.stamp_ns)
    tol = cfg.frame_tolerance_ns if cfg.frame_tolerance_ns is not None else _default_tolerance_ns(f_st, cfg)
    episodes: list[EpisodeTimeline] = []
    if not len(f_st):
        problems.append(Problem("camera_gap", f"{raw.source}: no camera frames"))
        return TimelineResult([], problems, tol, cam_hz, odom_hz)
    o = raw.odom
    for run in runs:
        st = o.stamp_ns[run]
        start = max(int(st[0]), int(f_st[0]) - tol)
        end = min(int(st[-1]), int(f_st[-1]) + tol)
        if end <= start:
            continue
        t = _grid(start, end, f_st, cam_hz >= cfg.phase_align_min_hz, cfg)
        j = _nearest(f_st, t)
        offset = f_st[j] - t
        has_frame = np.abs(offset) <= tol
        # Long frame gaps split the run; short ones stay as invalid ticks.
        keep = np.ones(len(t), bool)
        for a, b in _runs(~has_frame):
            if b - a > cfg.max_missing_ticks or a == 0 or b == len(t):
                keep[a:b] = False
                if b - a > cfg.max_missing_ticks:
                    problems.append(
                        Problem(
                            "camera_gap",
                            f"{raw.source}: no camera frame for {(b - a) * cfg.tick_ns / NS:.2f} s",
                            int(t[a]),
                            int(t[b - 1]),
                        )
                    )
        for a, b in _runs(keep):
            if b - a < cfg.min_ticks:
                problems.append(
                    Problem(
                        "too_short",
                        f"{raw.source}: span of {(b - a) * cfg.tick_ns / NS:.2f} s is shorter"
                        f" than {cfg.min_ticks * cfg.tick_ns / NS:.2f} s",
                        int(t[a]),
                        int(t[b - 1]),
                    )
                )
                continue
            episodes.append(
                _episode(raw, run, t[a:b], f_order[j[a:b]], offset[a:b], has_frame[a:b], len(episodes), cfg)
            )
    return TimelineResult(episodes, problems, tol, cam_hz, odom_hz)


def _episode(
    raw: RawLog,
    run: np.ndarray,
    t: np.ndarray,
    frame_pos: np.ndarray,
    offset: np.ndarray,
    has_frame: np.ndarray,
    segment_index: int,
    cfg: TimelineConfig,
) -> EpisodeTimeline:
    o = raw.odom
    st = o.stamp_ns[run]
    # Interpolate relative to the first stamp: float64 cannot hold epoch nanoseconds exactly.
    rel_t, rel_st = (t - st[0]).astype(np.float64), (st - st[0]).astype(np.float64)
    x = np.interp(rel_t, rel_st, o.x_m[run])
    y = np.interp(rel_t, rel_st, o.y_m[run])
    yaw = _interp_yaw(rel_t, rel_st, o.yaw_rad[run])
    v = np.interp(rel_t, rel_st, o.v_mps[run])
    w = np.interp(rel_t, rel_st, o.w_radps[run])
    lat = np.full(len(t), np.nan)
    lon = np.full(len(t), np.nan)
    if raw.gps is not None:
        fix = raw.gps.status >= 0
        g_st = raw.gps.stamp_ns[fix]
        if len(g_st) >= 2:
            order = np.argsort(g_st, kind="stable")
            g_st = g_st[order]
            g_rel = (g_st - st[0]).astype(np.float64)
            lat = np.interp(rel_t, g_rel, raw.gps.lat_deg[fix][order])
            lon = np.interp(rel_t, g_rel, raw.gps.lon_deg[fix][order])
            k = np.clip(np.searchsorted(g_st, t), 1, len(g_st) - 1)
            bracket = (g_st[k] - g_st[k - 1] <= cfg.gps_max_gap_ns) & (t >= g_st[0]) & (t <= g_st[-1])
            lat[~bracket] = np.nan
            lon[~bracket] = np.nan
    mode = np.full(len(t), CONTROL_UNKNOWN, dtype=np.int8)
    if raw.control is not None and len(raw.control.stamp_ns):
        order = np.argsort(raw.control.stamp_ns, kind="stable")
        c_st = raw.control.stamp_ns[order]
        k = np.searchsorted(c_st, t, side="right") - 1
        mode = np.where(k >= 0, raw.control.mode[order][np.maximum(k, 0)], CONTROL_UNKNOWN).astype(np.int8)
    frame_index = np.where(has_frame, raw.frames.index[frame_pos], -1).astype(np.int32)
    return EpisodeTimeline(
        segment_index,
        int(t[0]),
        t,
        x,
        y,
        yaw,
        v.astype(np.float32),
        w.astype(np.float32),
        lat,
        lon,
        mode,
        frame_index,
        np.where(has_frame, offset, 0).astype(np.int64),
        has_frame.copy(),
    )
