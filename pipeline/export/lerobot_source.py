"""What the LeRobot export reads from a build: per build episode, its runs of consecutive framed
ticks with every per-tick value the export's features need.

Inputs (paths from :mod:`fleetdata.schemas.layout`): ``episodes.parquet``, and per episode
``frames/``, ``timeline/``, ``samples/`` (absent: no labels) and, when the anchor stage ran,
``anchors/assignment.parquet`` (the samples' own ``anchor_id`` is null before it).

A run is a maximal span of consecutive ticks that each have a frame; a dropped or undecodable
frame ends one (a LeRobot episode must be gapless at its fps, so each run becomes one).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fleetdata.schemas import layout
from fleetdata.schemas.tables import HORIZON_WAYPOINTS, SPLITS
from fleetdata.schemas.trajectory import relative_poses


@dataclass(frozen=True)
class Run:
    """One gapless span of a build episode, all arrays with one row per tick.

    ``pose``: (n, 3) x_m, y_m, yaw_rad of the robot at each tick in the robot frame at the run's
    first tick (REP-103; yaw unwrapped, relative to the first tick's). ``velocity``: (n, 2) v_mps
    (forward speed) and w_radps (yaw rate, counter-clockwise positive) in base_link.
    ``sample_valid``: (n,) a training sample exists at the tick; where it does not,
    ``future_trajectory_m`` (n, 20, 3: dx_m, dy_m, dyaw_rad at t+0.2 … t+4.0 s, robot frame at t)
    and ``goal_xy_m`` (n, 2, robot frame at t) are 0 and ``anchor_id`` is -1 (also -1 where the
    anchor stage has not run). ``jpegs``: the build's 352x128 JPEG per tick."""

    episode: dict  # the build's episodes row
    ticks: np.ndarray
    jpegs: list[bytes]
    pose: np.ndarray
    velocity: np.ndarray
    sample_valid: np.ndarray
    future_trajectory_m: np.ndarray
    goal_xy_m: np.ndarray
    anchor_id: np.ndarray


def split_rank(split: str) -> tuple[int, str]:
    """Export order of a split with "all": schemas.tables.SPLITS order; others follow by name."""
    return (SPLITS.index(split), "") if split in SPLITS else (len(SPLITS), split)


def select_episodes(build: Path, split: str) -> list[dict]:
    """The build's episodes of ``split`` ("all": every split) that have a frames file, ordered by
    split (:func:`split_rank`), dataset, source and segment. Raises ValueError naming the
    build's splits when ``split`` is none of them."""
    rows = pq.read_table(build / layout.EPISODES).to_pylist()
    splits = sorted({r["split"] for r in rows}, key=split_rank)
    if split != "all" and split not in splits:
        raise ValueError(f"split {split!r} is not in the build (its splits: {', '.join(splits)}, or 'all')")
    chosen = [
        r
        for r in rows
        if (split == "all" or r["split"] == split)
        and (build / layout.FRAMES.format(episode_id=r["episode_id"])).is_file()
    ]
    return sorted(chosen, key=lambda r: (split_rank(r["split"]), r["dataset"], r["source"], r["segment_index"]))


def run_spans(ticks: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) row positions of the runs of consecutive values in sorted ``ticks``."""
    breaks = np.flatnonzero(np.diff(ticks) != 1) + 1
    return [(int(a), int(b)) for a, b in zip(np.r_[0, breaks], np.r_[breaks, len(ticks)], strict=True)]


def read_run_extents(build: Path, episode: dict) -> list[tuple[int, int]]:
    """(first tick, length) of each run of one build episode, in tick order (reads its frames'
    ticks only)."""
    path = build / layout.FRAMES.format(episode_id=episode["episode_id"])
    ticks = np.sort(pq.read_table(path, columns=["tick"]).column("tick").to_numpy().astype(np.int64))
    return [(int(ticks[start]), stop - start) for start, stop in run_spans(ticks)]


def read_run_jpegs(build: Path, episode: dict) -> list[list[bytes]]:
    """The JPEGs of each run of one build episode, in tick order (reads its frames only)."""
    path = build / layout.FRAMES.format(episode_id=episode["episode_id"])
    frames = pq.read_table(path, columns=["tick", "jpeg"]).sort_by("tick")
    ticks = frames.column("tick").to_numpy().astype(np.int64)
    jpegs = frames.column("jpeg").to_pylist()
    return [jpegs[start:stop] for start, stop in run_spans(ticks)]


def read_assignment(build: Path, episode_ids: list[str]) -> dict[str, dict[int, int]] | None:
    """The anchor stage's anchor id per tick of each of ``episode_ids`` (one read for all of
    them), or None where the anchor stage has not run."""
    path = build / layout.ANCHOR_ASSIGNMENT
    if not path.is_file():
        return None
    table = pq.read_table(
        path, columns=["episode_id", "tick", "anchor_id"], filters=[("episode_id", "in", sorted(set(episode_ids)))]
    )
    out: dict[str, dict[int, int]] = {eid: {} for eid in episode_ids}
    for eid, tick, anchor in zip(
        *(table.column(c).to_pylist() for c in ("episode_id", "tick", "anchor_id")), strict=True
    ):
        out[eid][tick] = anchor
    return out


def read_runs(
    build: Path, episode: dict, jpegs: bool = True, assignment: dict[str, dict[int, int]] | None = None
) -> Iterator[Run]:
    """The runs of one build episode, in tick order. ``jpegs=False``: runs with no JPEGs (their
    frames' ticks only are read). ``assignment``: :func:`read_assignment` of (at least) this
    episode, read once for many episodes; None: read here where needed."""
    eid = episode["episode_id"]
    columns = ["tick", "jpeg"] if jpegs else ["tick"]
    frames = pq.read_table(build / layout.FRAMES.format(episode_id=eid), columns=columns).sort_by("tick")
    ticks = frames.column("tick").to_numpy().astype(np.int64)
    frame_jpegs = frames.column("jpeg").to_pylist() if jpegs else None
    timeline = pq.read_table(
        build / layout.TIMELINE.format(episode_id=eid), columns=["tick", "x_m", "y_m", "yaw_rad", "v_mps", "w_radps"]
    ).sort_by("tick")
    row = _positions(timeline.column("tick").to_numpy(), ticks, f"timeline of episode {eid}")
    xyyaw = np.stack([timeline.column(c).to_numpy()[row] for c in ("x_m", "y_m", "yaw_rad")], axis=1)
    velocity = np.stack([timeline.column(c).to_numpy()[row] for c in ("v_mps", "w_radps")], axis=1)
    labels = _labels(build, eid, ticks, assignment)
    for start, stop in run_spans(ticks):
        span = slice(start, stop)
        yield Run(
            episode=episode,
            ticks=ticks[span],
            jpegs=frame_jpegs[span] if frame_jpegs is not None else [],
            pose=relative_pose(xyyaw[span]),
            velocity=velocity[span].astype(np.float32),
            **{name: values[span] for name, values in labels.items()},
        )


def relative_pose(xyyaw: np.ndarray) -> np.ndarray:
    """(n, 3) odometry poses (x_m, y_m, yaw_rad in the odom frame) as poses in the robot frame
    of the first, float32: float64 differences first, so a far odom origin costs no precision."""
    x0_m, y0_m, yaw0_rad = xyyaw[0]
    return relative_poses(x0_m, y0_m, yaw0_rad, xyyaw[:, 0], xyyaw[:, 1], xyyaw[:, 2]).astype(np.float32)


def _labels(
    build: Path, eid: str, ticks: np.ndarray, assignment: dict[str, dict[int, int]] | None
) -> dict[str, np.ndarray]:
    n = len(ticks)
    out = {
        "sample_valid": np.zeros(n, dtype=bool),
        "future_trajectory_m": np.zeros((n, HORIZON_WAYPOINTS, 3), dtype=np.float32),
        "goal_xy_m": np.zeros((n, 2), dtype=np.float32),
        "anchor_id": np.full(n, -1, dtype=np.int64),
    }
    path = build / layout.SAMPLES.format(episode_id=eid)
    if not path.is_file():
        return out
    samples = pq.read_table(path, columns=["tick", "traj_m", "goal_xy_m", "anchor_id"])
    at, found = _lookup(ticks, samples.column("tick").to_numpy())
    samples = samples.filter(pa.array(found))  # a sample whose tick lost its frame has no row here
    out["sample_valid"][at] = True
    out["future_trajectory_m"][at] = _fixed_lists(samples.column("traj_m")).reshape(-1, HORIZON_WAYPOINTS, 3)
    out["goal_xy_m"][at] = _fixed_lists(samples.column("goal_xy_m")).reshape(-1, 2)
    anchors = samples.column("anchor_id").fill_null(-1).to_numpy().astype(np.int64)
    out["anchor_id"][at] = _assigned_anchors(build, eid, samples.column("tick").to_numpy(), anchors, assignment)
    return out


def _assigned_anchors(
    build: Path,
    eid: str,
    sample_ticks: np.ndarray,
    anchors: np.ndarray,
    assignment: dict[str, dict[int, int]] | None,
) -> np.ndarray:
    """The samples' anchor ids, from the anchor stage's assignment where a sample's own is null."""
    if (anchors >= 0).all():
        return anchors
    if assignment is None or eid not in assignment:
        assignment = read_assignment(build, [eid])
        if assignment is None:
            return anchors
    assigned = assignment[eid]
    return np.array([a if a >= 0 else assigned.get(int(t), -1) for t, a in zip(sample_ticks, anchors, strict=True)])


def _fixed_lists(column) -> np.ndarray:
    return pc.list_flatten(column).to_numpy().astype(np.float32)


def _lookup(haystack: np.ndarray, needles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index in the sorted ``haystack`` of each needle found in it, mask of the needles found)."""
    if not len(haystack):
        return np.zeros(0, dtype=np.int64), np.zeros(len(needles), dtype=bool)
    at = np.searchsorted(haystack, needles).clip(0, len(haystack) - 1)
    found = haystack[at] == needles
    return at[found], found


def _positions(haystack: np.ndarray, needles: np.ndarray, what: str) -> np.ndarray:
    """Index in the sorted ``haystack`` of each of ``needles``, all of which must be in it."""
    at, found = _lookup(haystack, needles)
    if not found.all():
        raise ValueError(f"the {what} lacks ticks {needles[~found][:5].tolist()} that have frames")
    return at
