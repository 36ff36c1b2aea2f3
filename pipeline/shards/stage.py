"""Shards stage: frames + samples of one split -> chunked Parquet parts and WebDataset tars.

Inputs: ``frames`` (a ``frames/`` folder of ``<episode_id>.parquet`` FRAMES tables, or a mapping
episode id -> table) and ``samples`` (a ``samples/`` folder of ``<episode_id>.parquet`` SAMPLES
tables, or an iterable of SAMPLES tables, each holding whole episodes); only samples whose
``split`` is ``split`` are used. Episodes are processed one at a time, in file-name order for a
folder and in the given order for tables (memory: one table or episode plus one row group), so
pass tables in a fixed order (e.g. sorted by episode id) for reproducible shards.

Chunking, per episode (ticks ascending), with the episode's ``context_stride`` s (the samples'
column, one value per episode): a target t is *complete* when its 11 context frames, ticks
t-10·s, t-9·s, …, t, all exist. A chunk stores every tick from its first frame on (so a window is
a plain strided slice of it), so a complete target also needs the frames between its context
frames (always the case at s = 1). Targets lacking either are excluded, counted per episode and
reported as runs (``excluded_spans``, which the build turns into quarantine rows). The others
are grouped greedily: a target joins the current chunk when it lies fewer than
``chunk_targets`` ticks after the chunk's first target and every frame between is present;
otherwise it opens a new chunk whose frames start at t-10·s. So a chunk holds at most
``chunk_targets`` targets and ``chunk_targets + 10·s`` frames, and a frame is decoded about
``(n + 10·s) / n`` times per epoch instead of 11.

Output under ``out_dir`` (see :mod:`fleetdata.schemas.shard_format` for the byte layout):
``parquet/<split>/part-NNNNNN.parquet``, ``wds/<split>/shard-NNNNNN.tar`` and each folder's
index, ``shards/<format>/<split>.index.json`` (outside the shard folders, which hold shards
only). Chunks go to shards in order; a shard closes before the chunk that would take its payload
past ``shard_bytes``, and both formats cut at the same chunks, so part N and shard N hold the same
chunks. Same inputs and config give byte-identical files. Every file is written under a
temporary name and renamed; shard files of this split left from an earlier, larger run are removed.

The build writes them per shard group (:mod:`fleetdata.pipeline.shards.groups`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fleetdata.schemas import layout
from fleetdata.schemas.shard_format import (
    ARRAYS,
    FLAGS,
    FORMATS,
    MAX_FRAMES,
    Chunk,
    chunk_key,
    shard_name,
)
from fleetdata.schemas.shard_format.writer import ParquetShardWriter, TarShardWriter, index_bytes, shard_writer
from fleetdata.schemas.tables import CONTEXT_TICKS, IMAGE_HEIGHT, IMAGE_WIDTH
from fleetdata.schemas.validate import validate_table
from fleetdata.storage.atomic import write_bytes_atomic

# Stage version, for the DAG's task key: bump when the output for the same input changes (6: per shard group).
STAGE_VERSION = "6"
_EPISODE_CONSTANT = (
    "dataset_id",
    "embodiment_id",
    "robot_instance",
    "split",
    "scale_m",
    "context_stride",
    "camera_rate_hz",
    "odom_rate_hz",
)
MISSING_CONTEXT = "a context frame is missing"
MISSING_STRIDED = "a context frame, or a frame between two (a chunk holds every tick), is missing"


@dataclass(frozen=True)
class ShardConfig:
    chunk_targets: int = 64  # max targets (and target-tick span) per chunk: (64 + 10·s) / 64 decodes per sample
    shard_bytes: int = 256 * 1024 * 1024  # payload per shard, approximate (cut at chunk boundaries)
    formats: tuple[str, ...] = FORMATS

    def __post_init__(self):
        if not 1 <= self.chunk_targets <= MAX_FRAMES - CONTEXT_TICKS:  # frames of a stride-1 chunk
            raise ValueError(f"chunk_targets must be in 1..{MAX_FRAMES - CONTEXT_TICKS}, got {self.chunk_targets}")
        if self.shard_bytes <= 0:
            raise ValueError(f"shard_bytes must be > 0, got {self.shard_bytes}")
        if not self.formats or set(self.formats) - set(FORMATS) or len(set(self.formats)) != len(self.formats):
            raise ValueError(f"formats must be distinct names from {FORMATS}, got {self.formats}")


@dataclass(frozen=True)
class ShardInfo:
    path: str  # relative to out_dir, '/'-separated
    format: str  # 'parquet' or 'wds'
    split: str
    sha256: str
    n_chunks: int
    n_samples: int
    bytes: int


@dataclass(frozen=True)
class ExcludedSpan:
    """Consecutive targets of one episode left out of the shards (ticks and times inclusive)."""

    episode_id: str
    first_tick: int
    last_tick: int
    t_start_ns: int
    t_end_ns: int
    n_targets: int
    why: str  # MISSING_CONTEXT (MISSING_STRIDED at a context stride above 1) or "the episode has no frames"


@dataclass(frozen=True)
class ShardReport:
    split: str
    config: ShardConfig
    shards: tuple[ShardInfo, ...]  # every format's shards, format by format, in shard order
    indexes: tuple[str, ...]  # the index per format, relative to out_dir
    n_chunks: int  # per format
    n_samples: int  # per format
    excluded_spans: tuple[ExcludedSpan, ...] = ()  # targets left out, as runs of consecutive ones

    @property
    def excluded(self) -> dict[str, int]:
        """Episode id -> targets left out (a missing context frame, or no frames at all)."""
        out: dict[str, int] = {}
        for span in self.excluded_spans:
            out[span.episode_id] = out.get(span.episode_id, 0) + span.n_targets
        return out

    @property
    def n_excluded(self) -> int:
        return sum(self.excluded.values())


# --- chunking (pure) ------------------------------------------------------------------------------


def plan_chunks(
    frame_ticks: np.ndarray, target_ticks: np.ndarray, chunk_targets: int, context_stride: int = 1
) -> tuple[list[np.ndarray], np.ndarray]:
    """Group targets into chunks (module docstring). ``target_ticks`` ascending and unique;
    ``context_stride``: ticks between context frames. Returns per chunk the positions (into
    ``target_ticks``) of its targets, and the positions of the excluded targets (a context frame
    or, at a stride above 1, a frame between two is missing)."""
    span = CONTEXT_TICKS * context_stride
    top = int(max(frame_ticks.max(initial=-1), target_ticks.max(initial=-1))) + 1
    no_frame = np.ones(top, bool)
    no_frame[frame_ticks] = False
    t = target_ticks.astype(np.int64)
    gap = np.maximum.accumulate(np.where(no_frame, np.arange(top), -1))[t]  # latest tick <= t without a frame, or -1
    gapless = (t >= span) & (gap < t - span)  # every frame of t-span..t (the strided context among them)
    groups: list[list[int]] = []
    t_of, gap_of = t.tolist(), gap.tolist()  # Python ints: the loop runs once per target
    for i in np.flatnonzero(gapless).tolist():
        if groups:
            first, last = t_of[groups[-1][0]], t_of[groups[-1][-1]]
            if t_of[i] - first < chunk_targets and gap_of[i] <= last:  # no frame missing after the last target
                groups[-1].append(i)
                continue
        groups.append([i])
    return [np.asarray(g) for g in groups], np.flatnonzero(~gapless)


def _column(table: pa.Table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy().reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False)


def excluded_spans(samples: pa.Table, positions: np.ndarray, why: str) -> list[ExcludedSpan]:
    """Runs of consecutive ``positions`` (rows of one episode's ``samples``, sorted by tick)."""
    if not len(positions):
        return []
    ep_id = samples.column("episode_id")[0].as_py()
    ticks, t_ns = _column(samples, "tick"), _column(samples, "t_ns")
    runs = np.split(positions, np.flatnonzero(np.diff(positions) != 1) + 1)
    return [
        ExcludedSpan(ep_id, int(ticks[r[0]]), int(ticks[r[-1]]), int(t_ns[r[0]]), int(t_ns[r[-1]]), len(r), why)
        for r in runs
    ]


def episode_chunks(frames: pa.Table, samples: pa.Table, chunk_targets: int) -> tuple[list[Chunk], list[ExcludedSpan]]:
    """Chunks of one episode (tables of that episode only) and the targets it excludes."""
    ep_id = samples.column("episode_id")[0].as_py()
    samples = samples.sort_by("tick")
    ticks = _column(samples, "tick")
    if np.any(np.diff(ticks) == 0):
        raise ValueError(f"samples of episode {ep_id} repeat a tick")
    consts = {}
    for name in _EPISODE_CONSTANT:
        values = samples.column(name).unique().to_pylist()
        if len(values) != 1:
            raise ValueError(f"samples of episode {ep_id} have several values of {name}: {values[:5]}")
        consts[name] = values[0]
    if frames.column("episode_id").unique().to_pylist() not in ([ep_id], []):
        raise ValueError(f"frames table of episode {ep_id} holds other episodes")
    frame_ticks = _column(frames, "tick").astype(np.int64)
    if len(np.unique(frame_ticks)) != len(frame_ticks):
        raise ValueError(f"frames of episode {ep_id} repeat a tick")
    sizes = set(zip(_column(frames, "width").tolist(), _column(frames, "height").tolist()))
    if sizes - {(IMAGE_WIDTH, IMAGE_HEIGHT)}:
        raise ValueError(f"frames of episode {ep_id} are not all {IMAGE_WIDTH}x{IMAGE_HEIGHT}: {sorted(sizes)}")

    stride = consts["context_stride"]
    if chunk_targets + CONTEXT_TICKS * stride > MAX_FRAMES:
        raise ValueError(
            f"episode {ep_id}: chunks of {chunk_targets} targets at context stride {stride} would hold "
            f"more than {MAX_FRAMES} frames"
        )
    groups, excluded = plan_chunks(frame_ticks, ticks.astype(np.int64), chunk_targets, stride)
    jpeg_of = dict(zip(frame_ticks.tolist(), frames.column("jpeg").to_pylist()))
    labels = {
        name: _column(samples, name).astype(np.float32, copy=False).reshape(-1, *shape)
        for name, shape in ARRAYS.items()
    }
    flags = {f: _column(samples, f).astype(bool) for f in FLAGS}
    anchors = pc.fill_null(samples.column("anchor_id"), -1).to_numpy()
    distinct = _column(samples, "context_distinct_frames").astype(np.int16)
    goal_source = samples.column("goal_source").to_pylist()
    chunks = []
    for g in groups:
        first_tick = int(ticks[g[0]]) - CONTEXT_TICKS * stride
        last_tick = int(ticks[g[-1]])
        chunks.append(
            Chunk(
                chunk_id=chunk_key(ep_id, int(ticks[g[0]])),
                episode_id=ep_id,
                dataset_id=consts["dataset_id"],
                embodiment_id=consts["embodiment_id"],
                robot_instance=consts["robot_instance"],
                split=consts["split"],
                first_tick=first_tick,
                context_stride=stride,
                frames=tuple(jpeg_of[t] for t in range(first_tick, last_tick + 1)),
                target_ticks=ticks[g].astype(np.int32),
                **{k: v[g] for k, v in labels.items()},
                context_distinct_frames=distinct[g],
                goal_source=tuple(goal_source[i] for i in g),
                **{k: v[g] for k, v in flags.items()},
                anchor_id=anchors[g].astype(np.int16),
                scale_m=float(np.float32(consts["scale_m"])),
                camera_rate_hz=float(np.float32(consts["camera_rate_hz"])),
                odom_rate_hz=float(np.float32(consts["odom_rate_hz"])),
            )
        )
    return chunks, excluded_spans(samples, excluded, MISSING_CONTEXT if stride == 1 else MISSING_STRIDED)


# --- inputs ---------------------------------------------------------------------------------------


def _sample_tables(samples: str | Path | Iterable[pa.Table]) -> Iterator[tuple[str, pa.Table]]:
    """(episode id, its samples table), one episode at a time, in input order (folder: sorted by
    file name; tables: as given, the episodes of one table sorted). An episode must be whole in
    one table: its targets are chunked together."""
    if isinstance(samples, (str, Path)):
        for path in sorted(Path(samples).glob("*.parquet")):
            table = pq.read_table(path)
            if table.column("episode_id").unique().to_pylist() not in ([path.stem], []):
                raise ValueError(f"{path}: holds samples of other episodes than {path.stem}")
            yield path.stem, table
        return
    # pa.Table is Any to mypy, so a str could be an Iterable[pa.Table]: the isinstance above rules it out
    tables: Iterable[pa.Table] = samples
    seen: set[str] = set()
    for table in tables:
        for ep_id in sorted(table.column("episode_id").unique().to_pylist()):
            if ep_id in seen:
                raise ValueError(f"samples of episode {ep_id} come in more than one table")
            seen.add(ep_id)
            yield ep_id, table.filter(pc.equal(table.column("episode_id"), ep_id))


def _episode_inputs(
    frames: str | Path | Mapping[str, pa.Table], samples: str | Path | Iterable[pa.Table], split: str
) -> Iterator[tuple[str, pa.Table, pa.Table | None]]:
    """(episode id, its samples of ``split``, its frames or None), one episode at a time."""
    for ep_id, table in _sample_tables(samples):
        validate_table(table, "samples", where=f"samples of {ep_id}")
        table = table.filter(pc.equal(table.column("split"), split))
        if not table.num_rows:
            continue
        if isinstance(frames, (str, Path)):
            path = Path(frames) / f"{ep_id}.parquet"
            frame_table = pq.read_table(path) if path.exists() else None
        else:
            frame_table = frames.get(ep_id)
        if frame_table is not None:
            validate_table(frame_table, "frames", where=f"frames of {ep_id}")
        yield ep_id, table, frame_table


def write_shards(
    frames: str | Path | Mapping[str, pa.Table],
    samples: str | Path | Iterable[pa.Table],
    out_dir: str | Path,
    split: str,
    *,
    chunk_targets: int = ShardConfig.chunk_targets,
    shard_bytes: int = ShardConfig.shard_bytes,
    formats: tuple[str, ...] = FORMATS,
    group: str | None = None,
) -> ShardReport:
    """Write the shards of ``split`` (module docstring); return what was written, for the manifest.
    ``group`` (a :func:`fleetdata.schemas.layout.group_name`): write them as that shard group's,
    named by it, with its index at ``layout.SHARD_GROUP_INDEX`` (the build merges the groups'
    indexes), and remove only that group's shards left from an earlier, larger run."""
    cfg = ShardConfig(chunk_targets, shard_bytes, tuple(formats))
    out_dir = Path(out_dir)
    folders = {fmt: out_dir / layout.SHARDS.format(fmt=fmt, split=split) for fmt in cfg.formats}
    written: dict[str, list[dict]] = {fmt: [] for fmt in cfg.formats}
    open_shards: dict[str, ParquetShardWriter | TarShardWriter] = {}
    payload = 0
    spans: list[ExcludedSpan] = []

    def close_all() -> None:
        for fmt, w in open_shards.items():
            written[fmt].append(w.close())
        open_shards.clear()

    for ep_id, ep_samples, ep_frames in _episode_inputs(frames, samples, split):
        if ep_frames is None:
            ep_samples = ep_samples.sort_by("tick")
            spans += excluded_spans(ep_samples, np.arange(ep_samples.num_rows), "the episode has no frames")
            continue
        chunks, ep_spans = episode_chunks(ep_frames, ep_samples, cfg.chunk_targets)
        spans += ep_spans
        for chunk in chunks:
            size = chunk.payload_bytes()
            if open_shards and payload + size > cfg.shard_bytes:
                close_all()
            if not open_shards:
                payload = 0
                n = len(written[cfg.formats[0]])
                open_shards = {fmt: shard_writer(fmt, folders[fmt] / shard_name(fmt, n, group)) for fmt in cfg.formats}
            for w in open_shards.values():
                w.add(chunk)
            payload += size
    close_all()

    shards, indexes = [], []
    for fmt in cfg.formats:
        if group is None:
            index = layout.SHARD_INDEX.format(fmt=fmt, split=split)
        else:
            index = layout.SHARD_GROUP_INDEX.format(group=group, fmt=fmt, split=split)
        write_bytes_atomic(index_bytes(fmt, split, written[fmt]), out_dir / index)
        names = {s["name"] for s in written[fmt]}
        stale = shard_name(fmt, 0, group).replace("000000", "*")
        for old in folders[fmt].glob(stale):
            if old.name not in names:
                old.unlink()
        folder = layout.SHARDS.format(fmt=fmt, split=split)
        indexes.append(index)
        shards += [
            ShardInfo(f"{folder}/{s['name']}", fmt, split, s["sha256"], s["n_chunks"], s["n_samples"], s["bytes"])
            for s in written[fmt]
        ]
    first = written[cfg.formats[0]]
    return ShardReport(
        split,
        cfg,
        tuple(shards),
        tuple(indexes),
        sum(s["n_chunks"] for s in first),
        sum(s["n_samples"] for s in first),
        tuple(spans),
    )
