"""Human interventions from a control-mode stream: debouncing and the interventions table. Pure
functions, no I/O. Rates over driven distance and time (IR, NIR) are the deployment metrics'
(:mod:`fleetdata.pipeline.report.deployment`, from the build's timelines), defined there once.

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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleetdata.schemas.tables import CONTROL_MANUAL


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
