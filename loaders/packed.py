"""Packed batches: each decoded chunk crosses the worker -> trainer boundary (and PCIe) once; the
11-frame windows are cut where the batch is used.

Why: default collation copies every sample's 11 frames into shared memory, 1.5 MB per sample and
11 copies of each decoded frame; past a few hundred samples/s per worker that copy, not
decoding, bounds the loader, and the same 11x reaches the GPU. A packed batch carries only the
frames of chunks used for the first time in it; :class:`ChunkAssembler`, in the training process
and on the training device, keeps each worker's live chunks until their last use and cuts
``obs`` there. About (n + 10) / n frames per sample travel instead of 11.

A packed batch (dict), from one worker, holds consecutive plan positions (gaps only where samples
were skipped): ``worker`` int; ``new_visits`` list[int] and ``new_frames`` (tensors uint8
[F_v, 3, 128, 352]): chunks first used here; ``release`` list[int]: visits last used here;
``fields``: per dtype one [B, k] tensor holding every label of :func:`loaders.read.make_sample`
plus ``pos``, ``visit`` (the sample's chunk) and ``rel`` (index of its newest frame in the
chunk), laid out by ``layout`` (name, dtype, shape, column); ``episode_id`` list[str]. Few
tensors, because each tensor crossing processes costs a shared-memory file and a descriptor.
:meth:`ChunkAssembler.__call__` turns it into the batch default collation would have made.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import IterableDataset

from loaders.stream import ShardStream, Step
from schemas.tables import CONTEXT_FRAMES

_ROUTING = ("visit", "rel")  # transport only, not in the assembled batch


class PackedBatches(IterableDataset):
    """Packed batches of ``batch_size`` samples over ``stream`` (use with ``DataLoader(batch_size=None)``)."""

    def __init__(self, stream: ShardStream, batch_size: int):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.stream, self.batch_size = stream, batch_size

    def __iter__(self) -> Iterator[dict]:
        steps: list[Step] = []
        for step in self.stream.walk(shared_frames=True):
            if step.chunk is not None:
                steps.append(step)
            if len(steps) == self.batch_size:
                yield pack(steps)
                steps = []
        if steps:
            yield pack(steps)


def pack(steps: list[Step]) -> dict:
    """The packed batch of ``steps`` (consecutive steps of one worker, none skipped)."""
    fields = {k: torch.stack([s.chunk.labels[k][s.target] for s in steps]) for k in steps[0].chunk.labels}
    fields["pos"] = torch.tensor([s.pos for s in steps])
    fields["visit"] = torch.tensor([s.visit for s in steps])
    fields["rel"] = torch.tensor([int(s.chunk.chunk.target_ticks[s.target]) - s.chunk.chunk.first_tick
                                  for s in steps])
    groups: dict[torch.dtype, list[torch.Tensor]] = {}
    layout = []
    for name, t in fields.items():
        cols = groups.setdefault(t.dtype, [])
        layout.append((name, t.dtype, tuple(t.shape[1:]), sum(c.shape[1] for c in cols)))
        cols.append(t.reshape(len(steps), -1))
    return {"worker": steps[0].worker, "layout": layout,
            "fields": {str(dtype): torch.cat(cols, dim=1) for dtype, cols in groups.items()},
            "new_visits": [s.visit for s in steps if s.first], "new_frames": [s.chunk.frames for s in steps if s.first],
            "release": [s.visit for s in steps if s.last], "episode_id": [s.chunk.chunk.episode_id for s in steps]}


def unpack_fields(packed: dict) -> dict[str, torch.Tensor]:
    """The [B, ...] fields of a packed batch, each a contiguous tensor on the groups' device."""
    out = {}
    for name, dtype, shape, col in packed["layout"]:
        group = packed["fields"][str(dtype)]
        width = int(np.prod(shape, dtype=np.int64))
        out[name] = group[:, col:col + width].reshape(len(group), *shape).contiguous()
    return out


class HostBuffers:
    """Reusable host memory for assembled ``obs``. A buffer is handed out again only once every
    tensor made from it is gone (a weak reference to the numpy view the tensor wraps says so), so
    a loop that holds a batch or two at a time touches no fresh memory per batch: on the CPU,
    page-faulting 48 MB of new memory per batch costs more than cutting the windows."""

    def __init__(self, max_buffers: int = 4):
        self.max_buffers = max_buffers
        self._pool: list[list] = []  # [buffer, weak reference to the view in use, or None]

    def empty(self, shape: tuple[int, ...]) -> torch.Tensor:
        """An uninitialised uint8 tensor of ``shape``."""
        for entry in self._pool:
            buf, ref = entry
            if buf.shape[1:] == shape[1:] and buf.shape[0] >= shape[0] and (ref is None or ref() is None):
                view = buf[:shape[0]]
                entry[1] = weakref.ref(view)
                return torch.from_numpy(view)
        buf = np.empty(shape, np.uint8)
        if len(self._pool) < self.max_buffers:
            self._pool.append([buf, None])
            return self.empty(shape)
        return torch.from_numpy(buf)


class ChunkAssembler:
    """Consumer side of packed batches: holds live chunks per worker on ``device`` and returns full
    batches (``obs`` uint8 [B, 11, 3, 128, 352] and every field on ``device``, ``pos`` on the CPU
    for the resume count). Make one per iteration of a loader."""

    def __init__(self, device: torch.device | str | None = None):
        self.device = torch.device(device or "cpu")
        self._live: dict[tuple[int, int], torch.Tensor] = {}
        self._host = HostBuffers() if self.device.type == "cpu" else None

    @property
    def live_chunks(self) -> int:
        return len(self._live)

    def __call__(self, packed: dict) -> dict:
        w = packed["worker"]
        for v, frames in zip(packed["new_visits"], packed["new_frames"]):
            self._live[(w, v)] = frames.to(self.device, non_blocking=True)
        pos = unpack_fields({**packed, "layout": [f for f in packed["layout"] if f[0] == "pos"]})["pos"]
        moved = {**packed, "fields": {k: g.to(self.device, non_blocking=True) for k, g in packed["fields"].items()}}
        batch = unpack_fields(moved)
        first = CONTEXT_FRAMES - 1
        windows = [self._live[(w, v)][r - first:r + 1]
                   for v, r in zip(batch["visit"].tolist(), batch["rel"].tolist())]
        if self._host is None:
            batch["obs"] = torch.stack(windows)
        else:  # numpy's single-threaded copy: the trainer's thread pool would fight the workers for cores
            obs = self._host.empty((len(windows), *windows[0].shape))
            np.stack([w.numpy() for w in windows], out=obs.numpy())
            batch["obs"] = obs
        for v in packed["release"]:
            del self._live[(w, v)]
        for name in _ROUTING:
            del batch[name]
        batch |= {"pos": pos, "worker": torch.full_like(pos, w), "episode_id": packed["episode_id"]}
        return batch
