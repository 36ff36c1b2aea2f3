"""Human interventions from a control-mode stream: debouncing, the interventions table, exposure
and statistics. Pure functions, no I/O.

Input: control-mode messages of one log, ``stamp_ns`` (int64, the log's stamp clock) and ``mode``
(0 autonomous, 1 manual, anything else unknown), in any order. Only ``mode == 1`` is manual.

Debouncing (:func:`detect_interventions`): messages sorted by stamp form *runs* of equal
manual/not-manual state; a run *persists* when the time from its first message to the first
message of the next run (for the last run: to its last message, so a switch in a log's final
``min_switch_s`` is unconfirmed and ignored) is at least ``min_switch_s`` (the stage's default:
``schemas.interventions.MIN_TAKEOVER_S``, the shortest manual run the timelines count as a takeover).
The debounced state starts as the first persisting run's state and switches only at persisting
runs; shorter runs (one-message glitches) are absorbed into the state around them. A switch
happened between the run's first message and the message before it, so its time is estimated as
their midpoint, with ``*_err_ns`` = half their gap (a bound on the error). An intervention is a
debounced manual span: ``open_start`` when the log begins in it (start = first message, unknown
takeover), ``open_end`` when the log ends in it (end = last message).

Exposure (:func:`exposure_of`): time and distance driven over episode timelines, in total and
outside interventions ("autonomous"). Statistics (:func:`intervention_stats`) count only
interventions whose takeover lies in a log (not ``open_start``), so an intervention cut by a
segment boundary counts once.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fleetdata.schemas.tables import CONTROL_MANUAL, TICK_HZ


@dataclass(frozen=True)
class Intervention:
    """One debounced manual span of a log (times in ns on the log's stamp clock)."""

    start_ns: int
    end_ns: int
    start_err_ns: int
    end_err_ns: int
    open_start: bool
    open_end: bool

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def earliest_end_ns(self) -> int:
        """The earliest the hand-back can have been: ``end_ns`` minus its error bound. Motion up to
        here is surely the human's (preference pairs mask x+ after it)."""
        return self.end_ns - self.end_err_ns


def _midpoint(a_ns: int, b_ns: int) -> tuple[int, int]:
    """Estimate and error bound of a switch that happened in (a, b]."""
    return (a_ns + b_ns) // 2, (b_ns - a_ns + 1) // 2


def detect_interventions(stamp_ns: np.ndarray, mode: np.ndarray, min_switch_s: float) -> list[Intervention]:
    """Debounced manual spans of one log's control-mode messages (module docstring), in time order."""
    order = np.argsort(stamp_ns, kind="stable")
    t = np.asarray(stamp_ns, np.int64)[order]
    manual = np.asarray(mode)[order] == CONTROL_MANUAL
    if len(t) == 0:
        return []
    first = np.flatnonzero(np.concatenate([[True], manual[1:] != manual[:-1]]))  # first message of each run
    run_end = np.append(t[first[1:]], t[-1])  # next run's first message; the last run: its last message
    persists = run_end - t[first] >= round(min_switch_s * 1e9)
    if not persists.any():
        persists[0] = True  # nothing persists: the log's first state holds throughout
    runs = np.flatnonzero(persists)
    state = bool(manual[first[runs[0]]])
    spans: list[list] = []  # [start, start_err, open_start, end, end_err]
    if state:
        spans.append([int(t[0]), 0, True, None, 0])
    for r in runs[1:]:
        i = first[r]
        if bool(manual[i]) == state:
            continue
        at, err = _midpoint(int(t[i - 1]), int(t[i]))
        state = bool(manual[i])
        if state:
            spans.append([at, err, False, None, 0])
        else:
            spans[-1][3:] = [at, err]
    out = []
    for start, start_err, open_start, end, end_err in spans:
        open_end = end is None
        out.append(Intervention(start, int(t[-1]) if open_end else end, start_err, end_err, open_start, open_end))
    return out


def manual_mask(t_ns: np.ndarray, interventions: Sequence[Intervention]) -> np.ndarray:
    """Whether each time lies inside a debounced intervention [start, end)."""
    inside = np.zeros(len(t_ns), bool)
    for iv in interventions:
        inside |= (t_ns >= iv.start_ns) & (t_ns < iv.end_ns)
    return inside


@dataclass(frozen=True)
class Exposure:
    """How much driving a set of logs covers: total, and outside interventions ("autonomous")."""

    duration_s: float = 0.0
    distance_m: float = 0.0
    autonomous_duration_s: float = 0.0
    autonomous_distance_m: float = 0.0

    def __add__(self, other: Exposure) -> Exposure:
        return Exposure(*(a + b for a, b in zip(self.as_tuple(), other.as_tuple())))

    def as_tuple(self) -> tuple[float, float, float, float]:
        return self.duration_s, self.distance_m, self.autonomous_duration_s, self.autonomous_distance_m


def exposure_of(timelines: Iterable[pa.Table], interventions: Sequence[Intervention]) -> Exposure:
    """Exposure of episode timelines (20 Hz ticks, x_m / y_m in odom): each tick interval counts
    1/20 s and its straight-line distance, autonomous when its first tick is outside every
    intervention."""
    total = Exposure()
    for tl in timelines:
        t = tl.column("t_ns").to_numpy()
        step = np.hypot(np.diff(tl.column("x_m").to_numpy()), np.diff(tl.column("y_m").to_numpy()))
        auto = ~manual_mask(t[:-1], interventions)
        total += Exposure(len(step) / TICK_HZ, float(step.sum()), float(auto.sum()) / TICK_HZ, float(step[auto].sum()))
    return total


def _rate(count: int, amount: float) -> float | None:
    return count / amount if amount > 0 else None


def intervention_stats(interventions: pa.Table, exposure: Exposure) -> dict:
    """Statistics over an INTERVENTIONS table and the exposure it came from, JSON-ready:
    ``count`` (takeovers inside the logs), ``per_km`` / ``per_hour`` (per autonomous km / hour),
    ``km_per_intervention``, ``open_end`` (still manual at a log's end: durations are lower
    bounds), ``duration_s`` (mean, median, p90, min, max, total over counted ones), ``by_robot``
    (count per robot instance) and ``exposure``. Rates are None without exposure; duration figures
    None without interventions."""
    counted = interventions.filter(pc.invert(interventions.column("open_start")))
    n = counted.num_rows
    dur = counted.column("duration_s").to_numpy()
    auto_km, auto_h = exposure.autonomous_distance_m / 1000, exposure.autonomous_duration_s / 3600
    robots = counted.column("robot_instance").to_pylist()
    return {
        "count": n,
        "open_end": int(pc.sum(counted.column("open_end")).as_py() or 0),
        "per_km": _rate(n, auto_km),
        "per_hour": _rate(n, auto_h),
        "km_per_intervention": auto_km / n if n else None,
        "duration_s": {
            k: (float(f(dur)) if n else None)
            for k, f in (
                ("mean", np.mean),
                ("median", np.median),
                ("p90", lambda d: np.quantile(d, 0.9)),
                ("min", np.min),
                ("max", np.max),
                ("total", np.sum),
            )
        },
        "by_robot": {r: robots.count(r) for r in sorted(set(robots))},
        "exposure": {
            "hours": exposure.duration_s / 3600,
            "km": exposure.distance_m / 1000,
            "autonomous_hours": auto_h,
            "autonomous_km": auto_km,
        },
    }
