"""Reading chunks from shards with numpy only: what a reader needs without PyTorch.

:class:`ChunkReader` fetches chunk i of a :class:`~fleetdata.loaders.index.ChunkIndex` (a tar byte range
or a Parquet row group, through fsspec) and checks it: shard size against the index (a truncated
or replaced shard), tar range crc32, Parquet page checksums, member layout, label shapes and the
target count against the index. Any failure raises :class:`~fleetdata.loaders.index.ShardReadError`
naming the shard.

:func:`decode_frames` decodes a chunk's JPEGs into ``uint8 [F, 128, 352, 3]`` RGB; :func:`chunk_labels`
gives its per-target labels as numpy arrays (the fields and units of a sample, listed in
:mod:`fleetdata.loaders.read`); target ``j``'s 11 context frames are ``frames[context_window(chunk, j)]``.
The PyTorch datasets (:mod:`fleetdata.loaders.read` and up) build on these.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import simplejpeg

from fleetdata.loaders.index import ChunkIndex, ShardReadError, ShardRef
from fleetdata.schemas.shard_format import Chunk, context_slice, crc32
from fleetdata.schemas.shard_format.reader import chunk_from_members, chunks_from_table, iter_tar_members
from fleetdata.schemas.tables import CONTEXT_FRAMES, HORIZON_WAYPOINTS, IMAGE_HEIGHT, IMAGE_WIDTH

_READ_ERRORS = (OSError, ValueError, KeyError, EOFError, pa.ArrowException)


class ChunkReader:
    """Reads chunks of ``index``; keeps up to ``max_open`` shards open (a worker reads one shard
    at a time, in random chunk order). Not shared across processes: make one per worker."""

    def __init__(self, index: ChunkIndex, max_open: int = 4):
        self.index, self.max_open = index, max_open
        self._open: OrderedDict[int, tuple[Any, Any]] = OrderedDict()  # shard -> (open file, ParquetFile or None)

    def _shard(self, s: int) -> tuple[Any, Any]:
        if s in self._open:
            self._open.move_to_end(s)
            return self._open[s]
        ref: ShardRef = self.index.shards[s]
        fs, path = fsspec.core.url_to_fs(ref.url)
        size = fs.size(path)
        if size != ref.bytes:
            raise ValueError(f"{size} bytes, the index says {ref.bytes} (truncated or rewritten)")
        f = fs.open(path, "rb")
        handle = (f, pq.ParquetFile(f, page_checksum_verification=True) if ref.fmt == "parquet" else None)
        if handle[1] is not None and handle[1].metadata.num_row_groups != int((self.index.shard == s).sum()):
            raise ValueError(
                f"{handle[1].metadata.num_row_groups} row groups, the index lists "
                f"{int((self.index.shard == s).sum())} chunks"
            )
        self._open[s] = handle
        if len(self._open) > self.max_open:
            self._open.popitem(last=False)[1][0].close()
        return handle

    def read(self, i: int) -> Chunk:
        """Chunk ``i`` of the index, checked; raises :class:`ShardReadError`."""
        ix = self.index
        ref = ix.shards[ix.shard[i]]
        try:
            f, pf = self._shard(int(ix.shard[i]))
            if pf is not None:
                chunks = chunks_from_table(pf.read_row_group(int(ix.pos[i])))
                if len(chunks) != 1:
                    raise ValueError(f"row group {ix.pos[i]} holds {len(chunks)} chunks, expected 1")
                chunk = chunks[0]
            else:
                f.seek(int(ix.offset[i]))
                buf = f.read(int(ix.size[i]))
                if len(buf) != ix.size[i] or crc32(buf) != ix.crc32[i]:
                    raise ValueError(f"bytes {ix.offset[i]}..{ix.offset[i] + ix.size[i]} fail their crc32 (corrupt)")
                members = dict(iter_tar_members(buf))
                key = next(iter(members)).split(".", 1)[0]
                chunk = chunk_from_members(members, key)
            if chunk.n_targets != ix.n_targets[i]:
                raise ValueError(
                    f"chunk {chunk.chunk_id} has {chunk.n_targets} targets, the index says {ix.n_targets[i]}"
                )
            return chunk
        except _READ_ERRORS as exc:
            raise ShardReadError(f"shard {ref.url}: chunk {ix.pos[i]}: {type(exc).__name__}: {exc}") from exc

    def close(self) -> None:
        while self._open:
            self._open.popitem()[1][0].close()


def decode_frames(jpegs: Sequence[bytes], out: np.ndarray | None = None) -> np.ndarray:
    """JPEGs -> uint8 [F, 128, 352, 3] RGB (HWC), into ``out`` if given; raises ValueError on an
    undecodable or wrong-size frame.

    simplejpeg (libjpeg-turbo, exact IDCT and upsampling: the same pixels as OpenCV's decoder)
    writes straight into ``out``: measured 0.21 ms per frame against 0.31 ms for cv2.imdecode,
    which allocates every image, plus the copy out of it."""
    if out is None:
        out = np.empty((len(jpegs), IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8)
    for i, jpeg in enumerate(jpegs):
        try:
            height, width, _, _ = simplejpeg.decode_jpeg_header(jpeg)
            if (height, width) != (IMAGE_HEIGHT, IMAGE_WIDTH):
                raise ValueError(f"{width}x{height}")
            simplejpeg.decode_jpeg(jpeg, "RGB", buffer=out[i])
        except ValueError as exc:
            raise ValueError(f"frame {i} is not a decodable {IMAGE_WIDTH}x{IMAGE_HEIGHT} JPEG ({exc})") from None
    return out


LabelLayout = tuple[tuple[str, str, tuple[int, ...], int], ...]  # (name, numpy dtype, per-target shape, column)


def label_rows(labels: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], LabelLayout]:
    """Per-target label arrays ([n, ...] each) -> one [n, width] array per dtype, and where each
    label sits in it: a batch's labels are then a few row gathers, and cross processes as a few
    arrays instead of one tensor (and shared-memory file) per label."""
    groups: dict[str, list[np.ndarray]] = {}
    layout = []
    for name, a in labels.items():
        cols = groups.setdefault(a.dtype.str, [])
        layout.append((name, a.dtype.str, a.shape[1:], sum(c.shape[1] for c in cols)))
        cols.append(a.reshape(len(a), -1))
    return {dtype: np.ascontiguousarray(np.concatenate(cols, axis=1)) for dtype, cols in groups.items()}, tuple(layout)


def chunk_labels(chunk: Chunk) -> dict[str, np.ndarray]:
    """The per-target labels of ``chunk``, one [n_targets, ...] array each (a sample's fields
    without ``obs`` and ``episode_id``; may be read-only views of Arrow or tar buffers)."""
    n = chunk.n_targets
    return {
        "traj": chunk.traj_norm,
        "traj_m": chunk.traj_m,
        "vo": chunk.vo,
        "goal": chunk.goal_xy_m,
        "anchor_id": chunk.anchor_id.astype(np.int64),
        "anchor_mask": chunk.anchor_id >= 0,
        "goal_gps": np.array([s == "gps" for s in chunk.goal_source], bool),
        "stationary": chunk.stationary,
        "reversing": chunk.reversing,
        "near_intervention": chunk.near_intervention,
        "clipped": chunk.clipped,
        "tick": chunk.target_ticks.astype(np.int64),
        "context_stride": np.full(n, chunk.context_stride, np.int64),
        "context_distinct_frames": chunk.context_distinct_frames.astype(np.int64),
        "scale": np.full(n, chunk.scale_m, np.float32),
        "camera_rate_hz": np.full(n, chunk.camera_rate_hz, np.float32),
        "odom_rate_hz": np.full(n, chunk.odom_rate_hz, np.float32),
        "dataset_id": np.full(n, chunk.dataset_id, np.int64),
        "embodiment_id": np.full(n, chunk.embodiment_id, np.int64),
        "obs_mask": np.ones((n, CONTEXT_FRAMES), bool),
        "traj_mask": np.ones((n, HORIZON_WAYPOINTS), bool),
    }


def newest_frame(chunk: Chunk, j: int) -> int:
    """Index in ``chunk.frames`` of target ``j``'s tick, the newest of its 11 context frames."""
    return int(chunk.target_ticks[j]) - chunk.first_tick


def context_window(chunk: Chunk, j: int) -> slice:
    """The positions in ``chunk.frames`` of target ``j``'s 11 context frames (``context_stride`` apart)."""
    return context_slice(newest_frame(chunk, j), chunk.context_stride)
