"""Reading one chunk from a shard, decoding its frames once, and cutting it into samples.

:class:`ChunkReader` fetches chunk i of a :class:`~loaders.index.ChunkIndex` (a tar byte range
or a Parquet row group, through fsspec) and checks it: shard size against the index (a truncated
or replaced shard), tar range crc32, Parquet page checksums, member layout, label shapes and the
target count against the index. Any failure raises :class:`ShardReadError` naming the shard.

:func:`decode_chunk` decodes every frame once into ``uint8 [F, 3, 128, 352]`` (RGB, CHW);
:func:`make_sample` is then a view of 11 consecutive frames plus that target's labels.

Sample (tensors; frames REP-103, robot frame at the target tick):
``obs`` uint8 [11, 3, 128, 352] (ticks t-10..t), ``traj`` float32 [20, 3] (normalised),
``traj_m`` float32 [20, 3] (m, m, rad), ``vo`` float32 [10, 3], ``goal`` float32 [2] (m),
``scale`` float32 (m), ``anchor_id`` / ``dataset_id`` / ``embodiment_id`` / ``tick`` int64,
``obs_mask`` bool [11], ``traj_mask`` bool [20] (all true: incomplete windows are never
written), ``anchor_mask`` (anchor assigned), ``goal_gps``, ``stationary``, ``reversing``,
``near_intervention``, ``clipped`` bool, ``episode_id`` str.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import cv2
import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from loaders.index import ChunkIndex, ShardRef
from pipeline.shards_format import Chunk, chunk_from_members, chunks_from_table, crc32, iter_tar_members
from schemas.tables import CONTEXT_FRAMES, HORIZON_WAYPOINTS, IMAGE_HEIGHT, IMAGE_WIDTH

_READ_ERRORS = (OSError, ValueError, KeyError, EOFError, pa.ArrowException, cv2.error)


class ShardReadError(RuntimeError):
    """A shard is missing, truncated or corrupt; the message names it (and the chunk, if known)."""


class ChunkReader:
    """Reads chunks of ``index``; keeps up to ``max_open`` shards open (a worker reads one shard
    at a time, in random chunk order). Not shared across processes: make one per worker."""

    def __init__(self, index: ChunkIndex, max_open: int = 4):
        self.index, self.max_open = index, max_open
        self._open: OrderedDict[int, tuple] = OrderedDict()

    def _shard(self, s: int) -> tuple:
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
            raise ValueError(f"{handle[1].metadata.num_row_groups} row groups, the index lists "
                             f"{int((self.index.shard == s).sum())} chunks")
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
                raise ValueError(f"chunk {chunk.chunk_id} has {chunk.n_targets} targets, the index says {ix.n_targets[i]}")
            return chunk
        except _READ_ERRORS as exc:
            raise ShardReadError(f"shard {ref.url}: chunk {ix.pos[i]}: {type(exc).__name__}: {exc}") from exc

    def close(self) -> None:
        while self._open:
            self._open.popitem()[1][0].close()


@dataclass(frozen=True, eq=False)
class DecodedChunk:
    """A chunk with its frames decoded and labels as tensors (shared by its samples)."""

    chunk: Chunk
    frames: torch.Tensor  # uint8 [F, 3, H, W]
    labels: dict[str, torch.Tensor]  # per-target tensors, first axis = target


def decode_frames(jpegs: tuple[bytes, ...], out: np.ndarray | None = None) -> np.ndarray:
    """JPEGs -> uint8 [F, 3, 128, 352] RGB, into ``out`` if given; raises ValueError on an
    undecodable or wrong-size frame."""
    if out is None:
        out = np.empty((len(jpegs), 3, IMAGE_HEIGHT, IMAGE_WIDTH), np.uint8)
    for i, jpeg in enumerate(jpegs):
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR_RGB)
        if img is None or img.shape != (IMAGE_HEIGHT, IMAGE_WIDTH, 3):
            raise ValueError(f"frame {i} is not a decodable {IMAGE_WIDTH}x{IMAGE_HEIGHT} JPEG")
        out[i] = img.transpose(2, 0, 1)
    return out


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.tensor(a)  # a copy: label arrays may be read-only views of Arrow or tar buffers


def decode_chunk(chunk: Chunk, where: str = "", shared: bool = False) -> DecodedChunk:
    """Decode every frame of ``chunk`` once; ``where`` (the shard) goes into error messages.
    ``shared``: decode straight into shared memory, where a DataLoader worker's tensors must go
    anyway (saves a copy and fresh private pages per chunk)."""
    frames = torch.empty((len(chunk.frames), 3, IMAGE_HEIGHT, IMAGE_WIDTH), dtype=torch.uint8)
    if shared:
        frames.share_memory_()
    try:
        decode_frames(chunk.frames, frames.numpy())
    except ValueError as exc:
        raise ShardReadError(f"shard {where}: chunk {chunk.chunk_id}: {exc}") from exc
    n = chunk.n_targets
    t = _tensor
    labels = {
        "traj": t(chunk.traj_norm), "traj_m": t(chunk.traj_m), "vo": t(chunk.vo), "goal": t(chunk.goal_xy_m),
        "anchor_id": t(chunk.anchor_id.astype(np.int64)), "anchor_mask": t(chunk.anchor_id >= 0),
        "goal_gps": t(np.array([s == "gps" for s in chunk.goal_source], bool)),
        "stationary": t(chunk.stationary), "reversing": t(chunk.reversing),
        "near_intervention": t(chunk.near_intervention), "clipped": t(chunk.clipped),
        "tick": t(chunk.target_ticks.astype(np.int64)),
        "scale": torch.full((n,), chunk.scale_m, dtype=torch.float32),
        "dataset_id": torch.full((n,), chunk.dataset_id, dtype=torch.int64),
        "embodiment_id": torch.full((n,), chunk.embodiment_id, dtype=torch.int64),
        "obs_mask": torch.ones((n, CONTEXT_FRAMES), dtype=torch.bool),
        "traj_mask": torch.ones((n, HORIZON_WAYPOINTS), dtype=torch.bool),
    }
    return DecodedChunk(chunk, frames, labels)


def make_sample(d: DecodedChunk, j: int) -> dict:
    """Sample of target ``j`` of a decoded chunk (module docstring); ``obs`` is a view of its frames."""
    rel = int(d.chunk.target_ticks[j]) - d.chunk.first_tick
    sample = {name: value[j] for name, value in d.labels.items()}
    sample["obs"] = d.frames[rel - CONTEXT_FRAMES + 1: rel + 1]
    sample["episode_id"] = d.chunk.episode_id
    return sample

