"""The shard formats' contract, shared by the shards stage (writer) and ``loaders/`` (readers).

A *chunk* is a run of consecutive ticks of one episode: every frame from ``first_tick`` to its last
target tick (no gaps) plus the labels of each target tick in it; with ``context_stride`` s (ticks
between context frames, one value per chunk), target t's context is the 11 frames at positions
``t - first_tick - 10·s, …, t - first_tick`` (:func:`context_slice`: a plain strided slice). In
memory it is a :class:`Chunk`; on disk it is

- Parquet: one ``schemas.tables.CHUNKS`` row per chunk, **one row group per chunk** (so readers
  fetch a chunk by row-group index), data page checksums on;
- WebDataset tar: members ``<chunk_id>.json`` (ids, ticks, context stride, distinct-frame counts,
  flags, anchors, scale),
  ``<chunk_id>.{traj_m,traj_norm,vo,goal_xy_m}.npy`` (little-endian float32, shapes [n,20,3],
  [n,20,3], [n,10,3], [n,2]) and ``<chunk_id>.frame<i:04d>.jpg``; USTAR headers with mtime 0,
  uid/gid 0, mode 0644; keys are dot-free, so ``webdataset`` groups them into one sample.

Each ``<format>/<split>/`` folder holds ``index.json`` (:func:`index_bytes`): per shard its name,
sha256, size and counts, and per chunk ``n_targets``, ``dataset_id``, ``embodiment_id`` and, for
tars, the byte range (``offset``, ``size``) of its members and their ``crc32``. Readers address
and verify chunks through it without scanning shards.
"""

from __future__ import annotations

import io
import json
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from schemas.tables import CONTEXT_FRAMES, CONTEXT_TICKS, HORIZON_WAYPOINTS
from schemas.validate import conform

FORMATS = ("parquet", "wds")
INDEX_NAME = "index.json"
INDEX_VERSION = 1
ARRAYS = {"traj_m": (HORIZON_WAYPOINTS, 3), "traj_norm": (HORIZON_WAYPOINTS, 3),
          "vo": (CONTEXT_FRAMES - 1, 3), "goal_xy_m": (2,)}
FLAGS = ("stationary", "reversing", "near_intervention", "clipped")
INT16S = ("context_distinct_frames", "anchor_id")  # per-target int16 lists
MAX_FRAMES = 10_000  # per chunk: WebDataset frame member names have four digits
_META = ("chunk_id", "episode_id", "dataset_id", "embodiment_id", "robot_instance", "split", "first_tick",
         "context_stride")


def shard_name(fmt: str, index: int) -> str:
    return f"part-{index:06d}.parquet" if fmt == "parquet" else f"shard-{index:06d}.tar"


def context_slice(newest: int, stride: int) -> slice:
    """Positions in a chunk's ``frames`` of the 11 context frames ending at position ``newest``,
    ``stride`` ticks apart: newest - 10·stride, …, newest (ascending)."""
    return slice(newest - CONTEXT_TICKS * stride, newest + 1, stride)


def chunk_key(episode_id: str, first_target_tick: int) -> str:
    """The chunk id, also its WebDataset key: must stay free of dots and slashes."""
    if "." in episode_id or "/" in episode_id:
        raise ValueError(f"episode id {episode_id!r} contains '.' or '/': not usable as a WebDataset key")
    return f"{episode_id}_{first_target_tick:06d}"


@dataclass(frozen=True, eq=False)
class Chunk:
    """One chunk in memory. Per-target arrays share their first axis ``n`` with ``target_ticks``."""

    chunk_id: str
    episode_id: str
    dataset_id: int
    embodiment_id: int
    robot_instance: str
    split: str
    first_tick: int
    context_stride: int  # ticks between consecutive context frames (>= 1)
    frames: tuple[bytes, ...]  # JPEG of tick first_tick + i
    target_ticks: np.ndarray  # int32 [n], ascending
    traj_m: np.ndarray  # float32 [n, 20, 3]
    traj_norm: np.ndarray  # float32 [n, 20, 3]
    vo: np.ndarray  # float32 [n, 10, 3]
    context_distinct_frames: np.ndarray  # int16 [n], 1..11
    goal_xy_m: np.ndarray  # float32 [n, 2]
    goal_source: tuple[str, ...]
    stationary: np.ndarray  # bool [n], and the three flags below
    reversing: np.ndarray
    near_intervention: np.ndarray
    clipped: np.ndarray
    anchor_id: np.ndarray  # int16 [n], -1 = not assigned
    scale_m: float  # a float32 value

    @property
    def n_targets(self) -> int:
        return len(self.target_ticks)

    def payload_bytes(self) -> int:
        """Bytes of frames and labels, the measure shards are cut by (the same for both formats)."""
        return sum(map(len, self.frames)) + sum(getattr(self, k).nbytes for k in ARRAYS) + 64 * self.n_targets

    def check(self) -> None:
        """Raise ValueError unless every per-target field has ``n`` entries, distinct-frame counts are
        1..11 and every target's strided context is held."""
        n = self.n_targets
        for name, shape in ARRAYS.items():
            a = getattr(self, name)
            if a.dtype != np.float32 or a.shape != (n, *shape):
                raise ValueError(f"chunk {self.chunk_id}: {name} is {a.dtype}{list(a.shape)}, expected float32{[n, *shape]}")
        for name in (*FLAGS, *INT16S, "goal_source"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"chunk {self.chunk_id}: {name} has {len(getattr(self, name))} entries, expected {n}")
        distinct = self.context_distinct_frames
        if np.any(distinct < 1) or np.any(distinct > CONTEXT_FRAMES):
            raise ValueError(f"chunk {self.chunk_id}: context_distinct_frames {distinct.tolist()} not all in "
                             f"1..{CONTEXT_FRAMES}")
        if not isinstance(self.context_stride, int) or self.context_stride < 1:
            raise ValueError(f"chunk {self.chunk_id}: context_stride {self.context_stride!r} is not an int >= 1")
        rel = self.target_ticks.astype(np.int64) - self.first_tick
        if n == 0 or rel[0] < CONTEXT_TICKS * self.context_stride or np.any(np.diff(rel) <= 0) \
                or rel[-1] != len(self.frames) - 1:
            raise ValueError(f"chunk {self.chunk_id}: target ticks {self.target_ticks.tolist()} at context stride "
                             f"{self.context_stride} do not fit {len(self.frames)} frames from tick {self.first_tick}")


# --- Parquet rows ---------------------------------------------------------------------------------

def _nested(a: np.ndarray) -> pa.Array:
    """[n, ...] float32 -> one list<fixed_size_list<float32, prod(...)>> row."""
    flat = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), pa.float32()), int(np.prod(a.shape[1:])))
    return pa.ListArray.from_arrays(pa.array([0, len(a)], pa.int32()), flat)


def chunks_table(chunks: Sequence[Chunk]) -> pa.Table:
    """CHUNKS rows (validated) of ``chunks``, in order."""
    cols: dict[str, pa.Array] = {}
    for name in _META:
        cols[name] = pa.array([getattr(c, name) for c in chunks])
    cols["frames"] = pa.array([list(c.frames) for c in chunks], pa.list_(pa.binary()))
    cols["target_ticks"] = pa.array([c.target_ticks.tolist() for c in chunks], pa.list_(pa.int32()))
    for name in ARRAYS:
        cols[name] = pa.concat_arrays([_nested(getattr(c, name)) for c in chunks])
    cols["goal_source"] = pa.array([list(c.goal_source) for c in chunks], pa.list_(pa.string()))
    for name in FLAGS:
        cols[name] = pa.array([getattr(c, name).tolist() for c in chunks], pa.list_(pa.bool_()))
    for name in INT16S:
        cols[name] = pa.array([getattr(c, name).tolist() for c in chunks], pa.list_(pa.int16()))
    cols["scale_m"] = pa.array([c.scale_m for c in chunks], pa.float32())
    return conform(pa.table(cols), "chunks")


def _values(column: pa.ChunkedArray | pa.Array, row: int) -> pa.Array:
    """The list values of one row of a list column."""
    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    return col[row].values


def chunks_from_table(table: pa.Table) -> list[Chunk]:
    """Inverse of :func:`chunks_table` (bit-exact); raises ValueError on inconsistent rows."""
    out = []
    cols = {name: table.column(name).combine_chunks() for name in table.column_names}
    for r in range(table.num_rows):
        meta = {name: cols[name][r].as_py() for name in _META}
        arrays = {name: _values(cols[name], r).flatten().to_numpy(zero_copy_only=False).reshape(-1, *shape)
                  for name, shape in ARRAYS.items()}
        chunk = Chunk(**meta, frames=tuple(_values(cols["frames"], r).to_pylist()),
                      target_ticks=_values(cols["target_ticks"], r).to_numpy(zero_copy_only=False),
                      **arrays, goal_source=tuple(_values(cols["goal_source"], r).to_pylist()),
                      **{f: _values(cols[f], r).to_numpy(zero_copy_only=False) for f in (*FLAGS, *INT16S)},
                      scale_m=cols["scale_m"][r].as_py())
        chunk.check()
        out.append(chunk)
    return out


# --- WebDataset members ---------------------------------------------------------------------------

def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, dtype="<f4"), allow_pickle=False)
    return buf.getvalue()


def _from_npy(data: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """The float32 array of ``shape`` in ``data``, written by :func:`_npy`. The header must be
    exactly the one ``np.save`` writes for that shape; checking it byte for byte avoids
    ``np.load``'s header parser (``ast``, which CPython 3.11 can trip in forked workers)."""
    nbytes = 4 * int(np.prod(shape))
    expected = _npy(np.zeros(shape, "<f4"))
    header = expected[:len(expected) - nbytes]
    if not data.startswith(header) or len(data) != len(expected):
        raise ValueError(f"not a float32 {list(shape)} .npy member")
    return np.frombuffer(data, "<f4", offset=len(header)).reshape(shape)


def chunk_members(chunk: Chunk) -> list[tuple[str, bytes]]:
    """The tar members of one chunk, in their fixed order."""
    key = chunk.chunk_id
    meta = {name: getattr(chunk, name) for name in _META}
    meta |= {"target_ticks": chunk.target_ticks.tolist(), "goal_source": list(chunk.goal_source),
             "scale_m": chunk.scale_m, "n_frames": len(chunk.frames)}
    meta |= {f: getattr(chunk, f).tolist() for f in (*FLAGS, *INT16S)}
    members = [(f"{key}.json", json.dumps(meta, sort_keys=True, separators=(",", ":")).encode())]
    members += [(f"{key}.{name}.npy", _npy(getattr(chunk, name))) for name in ARRAYS]
    members += [(f"{key}.frame{i:04d}.jpg", jpeg) for i, jpeg in enumerate(chunk.frames)]
    return members


def chunk_from_members(members: Mapping[str, bytes], key: str) -> Chunk:
    """Inverse of :func:`chunk_members` for the members of ``key``; raises ValueError/KeyError."""
    meta = json.loads(members[f"{key}.json"])
    if meta["chunk_id"] != key:
        raise ValueError(f"member {key}.json describes chunk {meta['chunk_id']!r}")
    n = len(meta["target_ticks"])
    arrays = {name: _from_npy(members[f"{key}.{name}.npy"], (n, *shape)) for name, shape in ARRAYS.items()}
    chunk = Chunk(**{name: meta[name] for name in _META},
                  frames=tuple(members[f"{key}.frame{i:04d}.jpg"] for i in range(meta["n_frames"])),
                  target_ticks=np.asarray(meta["target_ticks"], np.int32), **arrays,
                  goal_source=tuple(meta["goal_source"]),
                  **{f: np.asarray(meta[f], bool) for f in FLAGS}, **{f: np.asarray(meta[f], np.int16) for f in INT16S},
                  scale_m=float(np.float32(meta["scale_m"])))
    chunk.check()
    return chunk




def crc32(data: bytes) -> int:
    return zlib.crc32(data) & 0xFFFFFFFF


# --- index ----------------------------------------------------------------------------------------

def index_bytes(fmt: str, split: str, shards: Sequence[Mapping]) -> bytes:
    """``index.json`` of one ``<format>/<split>`` folder: compact, sorted keys, so same content, same bytes.
    Each shard mapping has name, sha256, bytes, n_chunks, n_samples and ``chunks`` (per-chunk lists)."""
    doc = {"fleetdata.shard_index": INDEX_VERSION, "format": fmt, "split": split, "shards": list(shards)}
    return (json.dumps(doc, sort_keys=True, separators=(",", ":")) + "\n").encode()
