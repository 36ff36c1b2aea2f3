"""Read a log's control-mode and plan topics for preference pairs: the stage's only log I/O.

:func:`read_log_streams` streams one log through the log layer (:mod:`fleetdata.pipeline.logs`, chunk by
chunk) over the topics ``DatasetDef.topics["control_mode"]`` and
``["plan"]`` (first present wins) and returns a :class:`LogStreams`:

- every control-mode message's time and mode (``fleet_msgs/msg/ControlMode`` ``mode``, or
  ``std_msgs/msg/UInt8`` ``data``, which has no header and is timed by its receive time);
- every plan's time (``nav_msgs/msg/Path`` header stamp), and the full poses of only the plans a
  takeover can use (:class:`PlanKeeper`), so memory grows with the interventions, not the log.

Clock: ``"header"`` uses header stamps (the timelines' clock); ``"receive"`` (a log whose episodes
fell back to receive times) uses receive times, and a plan's pose times keep their offsets from
its header stamp. Plan poses are in ``Path.header.frame_id`` (checked downstream against the
odom frame), yaw from the quaternion (wrapped). Nothing raises for bad input: problems come back
as :class:`~fleetdata.pipeline.ingest.raw.Problem` (reasons from ``schemas.tables.QUARANTINE_REASONS``).
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleetdata.pipeline.logs import LogBroken, LogError, open_log
from fleetdata.pipeline.logs.messages import BadMsg, ControlMsg, PlanMsg, stamp_on
from fleetdata.pipeline.logs.topics import missing_detail, pick_topics
from fleetdata.schemas.problems import Problem
from fleetdata.schemas.registry import DatasetDef
from fleetdata.schemas.tables import CONTROL_MANUAL


@dataclass(frozen=True)
class Plan:
    """One published plan: ``stamp_ns`` (its time), poses at ``t_ns`` in frame ``frame_id``."""

    stamp_ns: int
    frame_id: str
    t_ns: np.ndarray  # int64
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray  # wrapped, as read


@dataclass(frozen=True)
class LogStreams:
    """What the preferences stage needs from a log. Arrays sorted by time."""

    control_stamp_ns: np.ndarray  # int64
    control_mode: np.ndarray  # int8
    plan_stamp_ns: np.ndarray  # int64, every plan
    plans: dict[int, Plan]  # by stamp: the plans a takeover can use (see PlanKeeper)
    topics: dict[str, str] = field(default_factory=dict)  # role -> topic used
    problems: list[Problem] = field(default_factory=list)


class PlanKeeper:
    """Streaming filter that keeps exactly the plans a takeover can use.

    A pair at tick t >= takeover uses the newest plan stamped before the takeover, and only if it
    is at most ``lookback_ns`` older than t. The takeover lies after the message preceding a
    manual message, so a plan matters only if its stamp is in [prev - lookback, s] for some manual
    message at s whose preceding control message is at prev. Those intervals (merged) are kept;
    plans are held briefly until no later control message can cover them. Assumes the control
    topic's messages arrive in stamp order (one publisher); plans may arrive in any order."""

    def __init__(self, lookback_ns: int):
        self.lookback_ns = lookback_ns
        self.kept: dict[int, Plan] = {}
        self._pending: deque[Plan] = deque()
        self._starts: list[int] = []  # merged intervals [start, end], ascending
        self._ends: list[int] = []
        self._prev_control: int | None = None

    def _covered(self, stamp_ns: int) -> bool:
        i = bisect.bisect_right(self._starts, stamp_ns) - 1
        return i >= 0 and stamp_ns <= self._ends[i]

    def on_plan(self, plan: Plan) -> None:
        if self._covered(plan.stamp_ns):
            self.kept[plan.stamp_ns] = plan
        else:
            self._pending.append(plan)

    def on_control(self, stamp_ns: int, manual: bool) -> None:
        if manual:
            lo = (stamp_ns if self._prev_control is None else self._prev_control) - self.lookback_ns
            if self._ends and lo <= self._ends[-1]:
                self._ends[-1] = max(self._ends[-1], stamp_ns)
            else:
                self._starts.append(lo)
                self._ends.append(stamp_ns)
            still: deque[Plan] = deque()
            for p in self._pending:
                if self._covered(p.stamp_ns):
                    self.kept[p.stamp_ns] = p
                else:
                    still.append(p)
            self._pending = still
        self._prev_control = stamp_ns
        # Later manual messages reach back at most to this message minus the lookback.
        horizon = stamp_ns - self.lookback_ns
        self._pending = deque(p for p in self._pending if p.stamp_ns >= horizon)


def _plan(msg: PlanMsg, clock: str) -> Plan:
    """A plan on ``clock``: on the receive clock its pose times keep their offsets from its stamp."""
    stamp = stamp_on(clock, msg.header_ns, msg.recv_ns)
    shift = stamp - msg.header_ns
    return Plan(stamp, msg.frame_id, msg.pose_ns + shift, msg.x_m, msg.y_m, msg.yaw_rad)


def read_log_streams(
    log_path: Path,
    ds: DatasetDef,
    source: str,
    max_plan_age_ns: int,
    clock: str = "header",
    window_ns: tuple[int, int] | None = None,
) -> LogStreams:
    """Stream the control-mode and plan topics of one log (module docstring).

    ``max_plan_age_ns``: the oldest plan (relative to a pair's tick) a pair may use; older plans'
    poses are not kept. A log that cannot be opened, lacks the control-mode topic or breaks off
    mid-way gives what was read plus a problem; a missing plan topic leaves ``plan_stamp_ns``
    empty (every pair then lacks a plan) plus a problem. ``window_ns``: [lo, hi] of plausible
    times on ``clock``; a message outside it is skipped (it would make a phantom takeover), one
    ``absurd_stamp`` problem per topic counting them."""
    if clock not in ("header", "receive"):
        raise ValueError(f"clock must be 'header' or 'receive', got {clock!r}")
    problems: list[Problem] = []
    control: list[tuple[int, int]] = []
    plan_stamps: list[int] = []
    keeper = PlanKeeper(max_plan_age_ns)
    topics: dict[str, str] = {}
    absurd: dict[str, list[int]] = {}  # topic -> stamps outside window_ns
    try:
        with open_log(log_path, source, ds) as log:
            topics = pick_topics(log.topics, ds.topics, ("control_mode", "plan"), ("control_mode",), source)
            if "plan" not in topics:
                problems.append(
                    Problem("missing_topic", missing_detail(source, "plan", ds.topics.get("plan", ()), log.topics))
                )
            try:
                for role, msg in log.read(topics):
                    if isinstance(msg, BadMsg):
                        problems.append(
                            Problem("undecodable_message", f"{source}: {msg.cause}; skipped", msg.recv_ns, msg.recv_ns)
                        )
                    elif window_ns is not None and not (
                        window_ns[0] <= stamp_on(clock, msg.header_ns, msg.recv_ns) <= window_ns[1]
                    ):
                        absurd.setdefault(topics[role], []).append(stamp_on(clock, msg.header_ns, msg.recv_ns))
                    elif isinstance(msg, ControlMsg):
                        stamp = stamp_on(clock, msg.header_ns, msg.recv_ns)
                        control.append((stamp, msg.mode))
                        keeper.on_control(stamp, msg.mode == CONTROL_MANUAL)
                    else:
                        assert isinstance(msg, PlanMsg)  # the only other topic read
                        plan = _plan(msg, clock)
                        plan_stamps.append(plan.stamp_ns)
                        keeper.on_plan(plan)
            except LogBroken as exc:
                problems.append(
                    Problem("unreadable", f"{exc.cause}; kept the messages before it", exc.after_recv_ns, None)
                )
            # parts of the container read past (a corrupt chunk, a cut tail): one row each
            problems.extend(Problem(d.reason, d.detail, d.first_ns, d.last_ns) for d in log.damage())
    except LogError as exc:
        problems.append(Problem(exc.reason, exc.detail))
    for topic, stamps in absurd.items():
        assert window_ns is not None  # stamps are only set aside against a window
        problems.append(
            Problem(
                "absurd_stamp",
                f"{source}: {len(stamps)} message(s) of {topic} skipped, their time lies outside "
                f"[{window_ns[0]}, {window_ns[1]}] ns (the log's episodes +- a margin), first: {stamps[0]}",
            )
        )
    c = np.array(sorted(control), np.int64).reshape(-1, 2)
    return LogStreams(
        c[:, 0].copy(), c[:, 1].astype(np.int8), np.sort(np.array(plan_stamps, np.int64)), keeper.kept, topics, problems
    )
