"""Preferences stage: one fleet log with control mode -> (context, x+, x-) pairs from human
interventions, an interventions table and counts of what was skipped.

Inputs (:func:`extract_preferences`): the log (read through :mod:`fleetdata.pipeline.preferences.read`:
control-mode and plan topics from ``DatasetDef.topics``), the ``episodes`` rows cut from it and
their ``timeline`` tables (exact 20 Hz ticks; x_m, y_m, yaw_rad in odom), optionally the video
stage's ``frames/<episode_id>.parquet`` folder, the K anchors (K, 20, 3; normalised) with the
dataset scale, and a :class:`PreferenceConfig`.

Pairs. Interventions are the debounced manual spans of the control-mode topic
(:mod:`fleetdata.pipeline.preferences.interventions`). For each, in the episode whose ticks hold its start,
the *start tick* is the first tick at or after the takeover; pair ticks are start tick + each of
``pair_offsets_ticks`` that is still before the intervention's end. At pair tick t (robot frame
at t, REP-103, metres / radians):

- x- (``x_minus_m``): the policy's last plan stamped at or before the takeover, resampled at
  t+0.2 … t+4.0 s (linear in x, y, unwrapped yaw; :func:`fleetdata.pipeline.preferences.traj.plan_trajectory`);
- x+ (``x_plus_m``): the executed poses at ticks t+4 … t+80 from the timeline, *masked at the
  hand-back*. Takeovers are often shorter than the 4 s horizon, and after the hand-back the policy
  drives again, so ``x_plus_valid`` marks the waypoints at or before the hand-back (the
  intervention's end at its earliest, :attr:`Intervention.earliest_end_ns`, so no marked waypoint
  is the policy's): a leading run of trues. The later waypoints are 0 in ``x_plus_m`` and must be
  ignored. Masking rather than cutting keeps every pair at the contract's fixed 20 waypoints (one
  tensor shape for a trainer). A candidate whose human segment (t to the hand-back) is shorter than
  ``min_human_s`` is skipped (``human_short``); the ``similar`` check and ``h_plus`` use the marked
  waypoints only;
- ``plan_age_ns`` = t - plan stamp; ``h_plus`` / ``h_minus``: nearest anchors (-1 without anchors);
- ``context_frames``: the JPEGs of ticks t-10·s, t-9·s, …, t, s being the dataset's
  ``context_stride`` as in the samples (fleet logs are 20 Hz: s = 1); every tick t-10·s … t must
  be valid, as for a sample (empty when no frames folder is given).

Skips are counted under the first failing check, in :data:`SKIP_REASONS` order: ``open_start``
and ``outside_episode`` once per intervention, the others once per candidate tick; context
frames are read last, only for candidates that passed every other check.

Outputs (:func:`write_preferences`, all atomic, same inputs same bytes) under the preferences folder,
per log ``KEY`` = :func:`fleetdata.schemas.layout.source_slug`: ``pairs/KEY.parquet`` (PREFERENCE_PAIRS, row groups of
``row_group_rows`` for random access), ``wds/KEY.tar`` (:mod:`fleetdata.pipeline.preferences.wds`),
``interventions/KEY.parquet`` (:data:`INTERVENTIONS`), ``quarantine/KEY.parquet`` (QUARANTINE,
stage "preferences") and ``summary/KEY.json`` (:meth:`PreferenceResult.summary`: counts, skips by
reason, stage version). Intervention rates over driven distance and time are the deployment
metrics' (:mod:`fleetdata.pipeline.report.deployment`), not this stage's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.pipeline.ingest.read_log import ABSURD_MARGIN_NS
from fleetdata.pipeline.preferences.interventions import Intervention, detect_interventions
from fleetdata.pipeline.preferences.read import LogStreams, Plan, read_log_streams
from fleetdata.pipeline.preferences.traj import (
    ade_m,
    executed_trajectory,
    human_waypoints,
    mask_trajectory,
    plan_covers,
    plan_trajectory,
)
from fleetdata.pipeline.preferences.wds import write_pairs_tar
from fleetdata.schemas.interventions import MIN_TAKEOVER_S
from fleetdata.schemas.layout import source_slug
from fleetdata.schemas.problems import Problem, quarantine_rows, quarantine_table
from fleetdata.schemas.registry import DatasetDef
from fleetdata.schemas.tables import (
    CONTEXT_TICKS,
    HORIZON_TICKS,
    HORIZON_WAYPOINTS,
    INTERVENTIONS,
    TICK_NS,
    WAYPOINT_HZ,
)
from fleetdata.schemas.trajectory import nearest_anchor, normalize_traj
from fleetdata.schemas.validate import conform
from fleetdata.storage.atomic import write_json_atomic, write_parquet_atomic

STAGE = "preferences"
STAGE_VERSION = "4"  # 2: x+ masked at the hand-back (x_plus_valid), human_short; 3: a log without
# episodes is named by its source identity, not its file name (its rows and file keys change); control and
# plan messages at absurd times are skipped (absurd_stamp); healthy logs unchanged; 4: the summary drops its
# whole-step "exposure" (the deployment metrics' half-step rule is the one definition)
PAIRS_ROW_GROUP_ROWS = 16
SKIP_REASONS = {
    "open_start": "the log begins in manual: no takeover moment and no plan before it",
    "outside_episode": "the start tick lies in no episode of the log (before, after or between episodes)",
    "horizon_cut": "t+4.0 s lies beyond the episode's last tick",
    "context_missing": "a tick of t-10·s..t (s: the context stride) is before the episode or not valid, "
    "or a context frame (every s-th of them) is missing",
    "no_plan": "no plan was published before the takeover (or the log has no plan topic)",
    "stale_plan": "the last plan before the takeover is older than max_plan_age_s at t",
    "plan_frame": "the plan is not in the odom frame, or its pose stamps do not increase",
    "plan_short": "the plan's poses do not span t .. t+4.0 s",
    "human_short": "the hand-back comes less than min_human_s after t: too little human motion for x+",
    "similar": "x+ and x- are nearly identical: ADE below min_ade_m",
}
WAYPOINT_PERIOD_S = 1 / WAYPOINT_HZ
FrameReader = Callable[[str, np.ndarray], dict[int, bytes]]  # (episode_id, ticks) -> tick -> JPEG


@dataclass(frozen=True)
class PreferenceConfig:
    """Stage parameters (SI units as named).

    ``min_switch_s``: a control mode must persist this long to count (the topic has one-message
    glitches of 0.1 s); ``pair_offsets_ticks``: pair ticks relative to each start tick (0 = the
    takeover; later ones inside the intervention); ``max_plan_age_s``: older plans are stale;
    ``min_ade_m``: pairs closer than this teach nothing; ``min_human_s``: the least time from a pair's
    tick to the hand-back, i.e. of human-driven x+ (at least one waypoint period, 0.2 s, so x+ has a
    waypoint); ``odom_frame``: the frame plans must be in (that of the timelines);
    ``anchor_use_yaw``: anchor distance includes dθ/π."""

    min_switch_s: float = MIN_TAKEOVER_S  # the takeover minimum of schemas.interventions
    pair_offsets_ticks: tuple[int, ...] = (0,)
    max_plan_age_s: float = 0.5
    min_ade_m: float = 0.1
    min_human_s: float = 1.0
    odom_frame: str = "odom"
    anchor_use_yaw: bool = False

    def __post_init__(self):
        offsets = tuple(int(k) for k in self.pair_offsets_ticks)
        object.__setattr__(self, "pair_offsets_ticks", offsets)  # a YAML list becomes a tuple
        if not offsets or any(k < 0 for k in offsets) or list(offsets) != sorted(set(offsets)):
            raise ValueError(f"pair_offsets_ticks must be ascending, unique, >= 0; got {offsets}")
        if (
            self.min_switch_s < 0
            or self.max_plan_age_s <= 0
            or self.min_ade_m < 0
            or self.min_human_s < WAYPOINT_PERIOD_S
        ):
            raise ValueError(f"invalid preference config {self}")

    @property
    def max_plan_age_ns(self) -> int:
        return round(self.max_plan_age_s * 1e9)

    @property
    def min_human_ns(self) -> int:
        return round(self.min_human_s * 1e9)


@dataclass(frozen=True)
class PreferenceResult:
    """Everything one log gave. ``skipped`` holds every reason of SKIP_REASONS (zeros included)."""

    source: str
    dataset: str
    pairs: pa.Table  # PREFERENCE_PAIRS
    interventions: pa.Table  # INTERVENTIONS
    skipped: dict[str, int]
    problems: pa.Table  # QUARANTINE, stage "preferences"

    def summary(self) -> dict:
        return {
            "source": self.source,
            "dataset": self.dataset,
            "interventions": self.interventions.num_rows,
            "pairs": self.pairs.num_rows,
            "skipped": dict(self.skipped),
            "problems": self.problems.num_rows,
            "version": STAGE_VERSION,
        }


@dataclass(frozen=True)
class WrittenFile:
    """A file :func:`write_preferences` wrote: path relative to its folder, kind, rows."""

    path: str
    kind: str
    rows: int


@dataclass(frozen=True)
class _Episode:
    """One episode's row and timeline arrays (odom frame; yaw re-unwrapped)."""

    row: dict
    t_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    valid: np.ndarray

    @staticmethod
    def of(row: dict, timeline: pa.Table) -> _Episode:
        t = timeline.column("t_ns").to_numpy()
        ticks = timeline.column("tick").to_numpy()
        if not np.array_equal(ticks, np.arange(len(t))) or np.any(np.diff(t) != TICK_NS):
            raise ValueError(f"timeline of {row['episode_id']} is not that episode's exact 20 Hz grid of ticks 0..n-1")
        col = lambda name: timeline.column(name).to_numpy().astype(np.float64)  # noqa: E731
        return _Episode(
            row,
            t,
            col("x_m"),
            col("y_m"),
            np.unwrap(col("yaw_rad")),
            timeline.column("valid").to_numpy(zero_copy_only=False),
        )

    def start_tick(self, t_ns: int) -> int | None:
        """First tick at or after ``t_ns``, if ``t_ns`` lies within the episode's span."""
        if len(self.t_ns) == 0 or not self.t_ns[0] <= t_ns <= self.t_ns[-1]:
            return None
        return int(-(-(t_ns - self.t_ns[0]) // TICK_NS))


@dataclass(frozen=True)
class _Pair:
    episode: _Episode
    intervention_index: int
    tick: int
    x_plus_m: np.ndarray  # (20, 3), 0 where not x_plus_valid
    x_plus_valid: np.ndarray  # (20,) bool: waypoint at or before the hand-back
    x_minus_m: np.ndarray  # (20, 3)
    plan_age_ns: int


def _plan_usable(plan: Plan, odom_frame: str) -> bool:
    return plan.frame_id == odom_frame and len(plan.t_ns) >= 2 and bool(np.all(np.diff(plan.t_ns) > 0))


def _context_ticks(tick: int, stride: int) -> np.ndarray:
    """The 11 context ticks of ``tick``, ``stride`` apart, ascending."""
    return np.arange(tick - CONTEXT_TICKS * stride, tick + 1, stride)


def _evaluate(
    ep: _Episode, tick: int, iv: Intervention, streams: LogStreams, cfg: PreferenceConfig, stride: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | str:
    """Masked x+, its mask, x- and plan age of a candidate at ``tick``, or the skip reason (checks
    in SKIP_REASONS order)."""
    if tick + HORIZON_TICKS >= len(ep.t_ns):
        return "horizon_cut"
    span = CONTEXT_TICKS * stride
    if tick < span or not ep.valid[tick - span : tick + 1].all():
        return "context_missing"
    j = int(np.searchsorted(streams.plan_stamp_ns, iv.start_ns, side="right")) - 1
    if j < 0:
        return "no_plan"
    t_ns, stamp = int(ep.t_ns[tick]), int(streams.plan_stamp_ns[j])
    if t_ns - stamp > cfg.max_plan_age_ns:
        return "stale_plan"
    plan = streams.plans[stamp]  # a fresh plan is always kept by the reader (PlanKeeper)
    if not _plan_usable(plan, cfg.odom_frame):
        return "plan_frame"
    if not plan_covers(plan.t_ns, t_ns):
        return "plan_short"
    hand_back = iv.earliest_end_ns
    if hand_back - t_ns < cfg.min_human_ns:
        return "human_short"
    valid = human_waypoints(t_ns, hand_back)
    x_plus = mask_trajectory(executed_trajectory(ep.x_m, ep.y_m, ep.yaw_rad, tick), valid)
    x_minus = plan_trajectory(
        plan.t_ns, plan.x_m, plan.y_m, plan.yaw_rad, t_ns, ep.x_m[tick], ep.y_m[tick], ep.yaw_rad[tick]
    )
    if ade_m(x_plus, x_minus, valid) < cfg.min_ade_m:
        return "similar"
    return x_plus, valid, x_minus, t_ns - stamp


def _vectors(a: list[np.ndarray]) -> pa.FixedSizeListArray:
    """(20, 3) arrays -> fixed-size list<float32, 60> rows (waypoint-major)."""
    flat = np.asarray(a, np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), HORIZON_WAYPOINTS * 3)


def _masks(a: list[np.ndarray]) -> pa.FixedSizeListArray:
    """(20,) bool arrays -> fixed-size list<bool, 20> rows."""
    flat = np.asarray(a, bool).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.bool_()), HORIZON_WAYPOINTS)


def _pairs_table(
    pairs: Sequence[_Pair], frames: Sequence[list[bytes]], h_plus: np.ndarray, h_minus: np.ndarray
) -> pa.Table:
    rows = {
        "pair_id": [f"{p.episode.row['episode_id']}_{p.intervention_index:03d}_{p.tick:06d}" for p in pairs],
        "episode_id": [p.episode.row["episode_id"] for p in pairs],
        "tick": pa.array([p.tick for p in pairs], pa.int32()),
        "t_ns": pa.array([int(p.episode.t_ns[p.tick]) for p in pairs], pa.int64()),
        "intervention_index": pa.array([p.intervention_index for p in pairs], pa.int32()),
        "robot_instance": [p.episode.row["robot_instance"] for p in pairs],
        "dataset_id": pa.array([p.episode.row["dataset_id"] for p in pairs], pa.int16()),
        "embodiment_id": pa.array([p.episode.row["embodiment_id"] for p in pairs], pa.int16()),
        "x_plus_m": _vectors([p.x_plus_m for p in pairs]),
        "x_plus_valid": _masks([p.x_plus_valid for p in pairs]),
        "x_minus_m": _vectors([p.x_minus_m for p in pairs]),
        "h_plus": pa.array(h_plus, pa.int16()),
        "h_minus": pa.array(h_minus, pa.int16()),
        "plan_age_ns": pa.array([p.plan_age_ns for p in pairs], pa.int64()),
        "context_frames": pa.array(list(frames), pa.list_(pa.binary())),
    }
    return conform(pa.table(rows), "preference_pairs")


def _problems_table(source: str, problems: Sequence[Problem]) -> pa.Table:
    return quarantine_table(quarantine_rows(source, STAGE, ((None, p) for p in problems)))


def _assign(
    interventions: Sequence[Intervention], episodes: Sequence[_Episode]
) -> list[tuple[_Episode, int, int] | None]:
    """Per intervention: (episode holding its start, start tick, index within that episode) or None."""
    out: list[tuple[_Episode, int, int] | None] = []
    count: dict[str, int] = {}  # episode id -> its interventions so far
    for iv in interventions:
        hit = next(((ep, k) for ep in episodes if (k := ep.start_tick(iv.start_ns)) is not None), None)
        if hit is None:
            out.append(None)
            continue
        ep_id = hit[0].row["episode_id"]
        out.append((hit[0], hit[1], count.get(ep_id, 0)))
        count[ep_id] = count.get(ep_id, 0) + 1
    return out


def _candidates(
    interventions: Sequence[Intervention],
    placed: Sequence[tuple[_Episode, int, int] | None],
    streams: LogStreams,
    cfg: PreferenceConfig,
    stride: int,
    skipped: dict[str, int],
) -> list[tuple[int, _Pair]]:
    """Pairs passing every check but the frames, as (log index of the intervention, pair); counts
    the others into ``skipped``."""
    found = []
    for n, (iv, where) in enumerate(zip(interventions, placed)):
        if iv.open_start or where is None:
            skipped["open_start" if iv.open_start else "outside_episode"] += 1
            continue
        ep, start_tick, index = where
        for k in cfg.pair_offsets_ticks:
            tick = start_tick + k
            if tick < len(ep.t_ns) and ep.t_ns[tick] >= iv.end_ns:
                break  # this and later offsets are past the intervention: not candidates
            got = _evaluate(ep, tick, iv, streams, cfg, stride)
            if isinstance(got, str):
                skipped[got] += 1
            else:
                found.append((n, _Pair(ep, index, tick, *got)))
    return found


def _with_frames(
    found: list[tuple[int, _Pair]], read_frames: FrameReader | None, stride: int, skipped: dict[str, int]
) -> tuple[list[tuple[int, _Pair]], list[list[bytes]]]:
    """The candidates whose 11 context frames (``stride`` ticks apart) exist, with them (one read
    per episode); without a reader every candidate, with no frames."""
    if read_frames is None:
        return found, [[] for _ in found]
    context = {id(p): _context_ticks(p.tick, stride) for _, p in found}
    jpegs: dict[str, dict[int, bytes]] = {}
    for ep_id in dict.fromkeys(p.episode.row["episode_id"] for _, p in found):
        ticks = np.unique(np.concatenate([context[id(p)] for _, p in found if p.episode.row["episode_id"] == ep_id]))
        jpegs[ep_id] = read_frames(ep_id, ticks)
    kept, frames = [], []
    for n, pair in found:
        have = jpegs[pair.episode.row["episode_id"]]
        if any(int(t) not in have for t in context[id(pair)]):
            skipped["context_missing"] += 1
            continue
        kept.append((n, pair))
        frames.append([have[int(t)] for t in context[id(pair)]])
    return kept, frames


def _interventions_table(
    source: str,
    ids: Mapping,
    interventions: Sequence[Intervention],
    placed: Sequence[tuple[_Episode, int, int] | None],
    plan_stamp_ns: np.ndarray,
    n_pairs: np.ndarray,
) -> pa.Table:
    rows = []
    for n, (iv, where) in enumerate(zip(interventions, placed)):
        j = int(np.searchsorted(plan_stamp_ns, iv.start_ns, side="right")) - 1
        rows.append(
            {
                "source": source,
                "dataset_id": ids["dataset_id"],
                "embodiment_id": ids["embodiment_id"],
                "robot_instance": ids["robot_instance"],
                "log_index": n,
                "episode_id": where[0].row["episode_id"] if where else None,
                "intervention_index": where[2] if where else None,
                "start_ns": iv.start_ns,
                "end_ns": iv.end_ns,
                "duration_s": iv.duration_s,
                "start_err_ns": iv.start_err_ns,
                "end_err_ns": iv.end_err_ns,
                "open_start": iv.open_start,
                "open_end": iv.open_end,
                "plan_stamp_ns": int(plan_stamp_ns[j]) if j >= 0 and not iv.open_start else None,
                "n_pairs": int(n_pairs[n]),
            }
        )
    return conform(pa.Table.from_pylist(rows, schema=INTERVENTIONS), "interventions")


def preferences_from_streams(
    streams: LogStreams,
    source: str,
    dataset: str,
    episodes_rows: Sequence[dict],
    timelines: Mapping[str, pa.Table],
    read_frames: FrameReader | None,
    anchors: np.ndarray | None,
    scale_m: float | None,
    cfg: PreferenceConfig = PreferenceConfig(),
    context_stride: int = 1,
) -> PreferenceResult:
    """The stage on already-read streams (module docstring). ``read_frames(episode_id, ticks)``
    returns the JPEGs it has of those ticks (None: pairs without frames); it is the only I/O.
    ``context_stride``: ticks between context frames (the dataset's)."""
    if anchors is not None and not (scale_m is not None and scale_m > 0):
        raise ValueError(f"anchors need the positive dataset scale_m they were normalised with, got {scale_m}")
    if context_stride < 1:
        raise ValueError(f"context_stride must be >= 1, got {context_stride}")
    episodes = [_Episode.of(row, timelines[row["episode_id"]]) for row in episodes_rows]
    # A log without episodes has nothing to pair or weigh (ingest has quarantined it).
    interventions = (
        detect_interventions(streams.control_stamp_ns, streams.control_mode, cfg.min_switch_s) if episodes else []
    )
    placed = _assign(interventions, episodes)
    skipped = dict.fromkeys(SKIP_REASONS, 0)
    found = _candidates(interventions, placed, streams, cfg, context_stride, skipped)
    kept, frames = _with_frames(found, read_frames, context_stride, skipped)
    pairs = [p for _, p in kept]
    if anchors is not None and pairs:
        assert scale_m is not None  # checked with the anchors above
        x_plus = normalize_traj(np.stack([p.x_plus_m for p in pairs]), scale_m)
        x_minus = normalize_traj(np.stack([p.x_minus_m for p in pairs]), scale_m)
        valid = np.stack([p.x_plus_valid for p in pairs])
        h_plus = nearest_anchor(x_plus, anchors, cfg.anchor_use_yaw, valid).astype(np.int16)
        h_minus = nearest_anchor(x_minus, anchors, cfg.anchor_use_yaw).astype(np.int16)
    else:
        h_plus = h_minus = np.full(len(pairs), -1, np.int16)
    n_pairs = np.bincount(np.array([n for n, _ in kept], np.int64), minlength=len(interventions))
    ids = episodes_rows[0] if episodes_rows else {}
    return PreferenceResult(
        source,
        dataset,
        _pairs_table(pairs, frames, h_plus, h_minus),
        _interventions_table(source, ids, interventions, placed, streams.plan_stamp_ns, n_pairs),
        skipped,
        _problems_table(source, streams.problems),
    )


def frames_reader(frames_dir: Path) -> FrameReader:
    """Reads the JPEGs of given ticks from ``frames_dir/<episode_id>.parquet`` (FRAMES schema),
    touching only the row groups that hold them; a missing file has no frames."""

    def read(episode_id: str, ticks: np.ndarray) -> dict[int, bytes]:
        path = frames_dir / f"{episode_id}.parquet"
        if not path.is_file():
            return {}
        table = pq.read_table(path, columns=["tick", "jpeg"], filters=[("tick", "in", [int(t) for t in ticks])])
        return dict(zip(table.column("tick").to_pylist(), table.column("jpeg").to_pylist()))

    return read


def extract_preferences(
    log_path: Path,
    dataset_def: DatasetDef,
    episodes_rows: Sequence[dict],
    timelines: Mapping[str, pa.Table],
    frames_dir: Path | None,
    anchors: np.ndarray | None,
    scale_m: float | None,
    cfg: PreferenceConfig = PreferenceConfig(),
    source: str | None = None,
) -> PreferenceResult:
    """Pairs, interventions, skip counts and problems of one log (module docstring).

    ``episodes_rows``: the EPISODES rows (dicts) cut from this log, ``timelines`` their TIMELINE
    tables by episode id; ``frames_dir``: the video stage's ``frames/`` folder or None; ``anchors``
    (K, 20, 3) normalised with ``scale_m`` (m), or None (anchor ids -1). Streams are read on the
    clock the episodes use. Never raises for bad input: an unreadable log or missing topic becomes
    a problem row and yields what could be read. ``source``: the log's identity (relative to its
    root, as ingest spells it; a build always passes it, as a log without episodes has no row to
    take it from); by default the episodes rows', else the file name."""
    if source is None:
        source = episodes_rows[0]["source"] if episodes_rows else Path(log_path).name
    clock = "receive" if any(r["stamp_source"] == "receive" for r in episodes_rows) else "header"
    window = None
    if episodes_rows:  # ingest screened the log's absurd times; these topics get the same margin
        lo = min(r["t_start_ns"] for r in episodes_rows) - ABSURD_MARGIN_NS
        hi = max(r["t_start_ns"] + r["n_ticks"] * TICK_NS for r in episodes_rows) + ABSURD_MARGIN_NS
        window = (lo, hi)
    streams = read_log_streams(Path(log_path), dataset_def, source, cfg.max_plan_age_ns, clock, window)
    return preferences_from_streams(
        streams,
        source,
        dataset_def.name,
        episodes_rows,
        timelines,
        frames_reader(Path(frames_dir)) if frames_dir is not None else None,
        anchors,
        scale_m,
        cfg,
        dataset_def.context_stride,
    )


def write_pairs_parquet(pairs: pa.Table, path: Path, row_group_rows: int = PAIRS_ROW_GROUP_ROWS) -> None:
    """Write PREFERENCE_PAIRS rows atomically, in row groups of ``row_group_rows`` so a loader
    reads one pair without the whole file."""
    write_parquet_atomic(pairs, path, row_group_size=row_group_rows)


def write_preferences(
    result: PreferenceResult, out_dir: Path, row_group_rows: int = PAIRS_ROW_GROUP_ROWS
) -> list[WrittenFile]:
    """Write one log's outputs under ``out_dir`` (the preferences folder; layout in the module
    docstring); returns what was written, paths relative to ``out_dir``."""
    key = source_slug(result.dataset, result.source)  # the file stem: dot- and slash-free
    out_dir = Path(out_dir)
    files = [
        WrittenFile(f"pairs/{key}.parquet", "preference_pairs", result.pairs.num_rows),
        WrittenFile(f"wds/{key}.tar", "wds", result.pairs.num_rows),
        WrittenFile(f"interventions/{key}.parquet", "interventions", result.interventions.num_rows),
        WrittenFile(f"quarantine/{key}.parquet", "quarantine", result.problems.num_rows),
        WrittenFile(f"summary/{key}.json", "json", 1),
    ]
    write_pairs_parquet(result.pairs, out_dir / files[0].path, row_group_rows)
    write_pairs_tar(result.pairs, out_dir / files[1].path)
    write_parquet_atomic(result.interventions, out_dir / files[2].path)
    write_parquet_atomic(result.problems, out_dir / files[3].path)
    write_json_atomic(result.summary(), out_dir / files[4].path)
    return files
