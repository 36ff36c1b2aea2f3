"""Packed batches: each decoded chunk crosses the worker -> trainer boundary (and PCIe) once; the
11-frame windows are cut where the batch is used.

Why: default collation copies every sample's 11 frames into shared memory, 1.5 MB per sample and
11 copies of each decoded frame; past a few hundred samples/s per worker that copy, not
decoding, bounds the loader, and the same 11x reaches the GPU. A packed batch carries only the
frames of chunks used for the first time in it; :class:`ChunkAssembler`, in the training process
and on the training device, keeps each worker's live chunks until their last use and cuts
``obs`` there. About (n + 10) / n frames per sample travel instead of 11.

A packed batch (dict), from one worker, holds consecutive plan positions (gaps only where samples
were skipped): ``worker`` int (plan slot); ``loader_worker`` int (DataLoader worker id);
``new_visits`` list[int] and ``new_frames`` (tensors uint8 [F_v, 3, 128, 352], channels-last
memory): chunks first used here; ``release`` list[int]: visits last used here;
``fields``: per numpy dtype one [B, k] array holding every label of :func:`fleetdata.loaders.read.make_sample`
plus ``pos``, ``visit`` (the sample's chunk) and ``rel`` (index of its newest frame in the
chunk; with its ``context_stride`` label, where its window lies), laid out by ``layout`` (name,
dtype, shape, column); ``episode_id`` list[str]. Labels travel as a few numpy arrays, pickled
inline: each tensor crossing processes would cost a shared-memory file and a descriptor passed
over a socket, only the frames are worth that.
:meth:`ChunkAssembler.__call__` turns it into the batch default collation would have made.
"""

from __future__ import annotations

import weakref
from collections import deque
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from fleetdata.loaders.chunks import newest_frame
from fleetdata.loaders.read import channels_first, label_views, new_frames
from fleetdata.loaders.stream import ShardStream, Step, loaded
from fleetdata.schemas.shard_format import context_slice
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH

_ROUTING = ("visit", "rel")  # transport only, not in the assembled batch
RECENT_BUFFERS = 64  # released frame buffers the trainer keeps mapped, per loader iteration


def as_sent(packed: dict[str, Any]) -> dict[str, Any]:
    """DataLoader ``collate_fn`` for packed batches: keep the numpy label arrays as they are (the
    default would turn them into tensors, one shared-memory file each)."""
    return packed


class FrameBuffers:
    """Worker side: the frame buffers chunks are decoded into, recycled once the trainer has
    assembled the batch that last used them.

    Why: fresh shared memory costs a page fault per 4 KiB page on first touch, in the worker and
    again in the trainer (measured: about a quarter of a worker's time per sample); a recycled
    buffer is mapped already on both sides (torch maps a storage the receiver still holds only
    once, and :class:`ChunkAssembler` holds recent ones). ``assembled[worker]`` is the number of
    this worker's batches the trainer has assembled (a shared tensor the trainer advances); a
    buffer last used in batch b is handed out again once that count exceeds b. Nothing waits:
    with no buffer free, a new one is made, so the count stays at the pool plus the batches in
    flight.
    """

    def __init__(self, assembled: torch.Tensor, worker: int, shared: bool):
        self.assembled, self.worker, self.shared = assembled, worker, shared
        self._free: list[torch.Tensor] = []
        self._pending: list[tuple[int, torch.Tensor]] = []  # (batch of last use, buffer)
        self._owner: dict[int, torch.Tensor] = {}  # storage address -> its buffer

    def alloc(self, n_frames: int) -> torch.Tensor:
        """A uint8 [n_frames, 128, 352, 3] buffer (contents undefined)."""
        done = int(self.assembled[self.worker])
        self._free += [buf for b, buf in self._pending if b < done]
        self._pending = [(b, buf) for b, buf in self._pending if b >= done]
        for k, buf in enumerate(self._free):
            if buf.shape[0] >= n_frames:
                return self._free.pop(k)[:n_frames]
        buf = new_frames((n_frames, IMAGE_HEIGHT, IMAGE_WIDTH, 3), self.shared)
        self._owner[buf.untyped_storage().data_ptr()] = buf
        return buf

    def release(self, frames: torch.Tensor, batch: int) -> None:
        """``frames`` (decoded into one of these buffers) is last used in this worker's batch ``batch``."""
        self._pending.append((batch, self._owner[frames.untyped_storage().data_ptr()]))


class PackedBatches(IterableDataset[dict[str, Any]]):
    """Packed batches of ``batch_size`` samples over ``stream``
    (use with ``DataLoader(batch_size=None, collate_fn=as_sent)``). With ``assembled`` (a shared
    int64 tensor, one zero per DataLoader worker, advanced by the :class:`ChunkAssembler` of the
    same iteration) frame buffers are recycled (:class:`FrameBuffers`)."""

    def __init__(self, stream: ShardStream, batch_size: int, assembled: torch.Tensor | None = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.stream, self.batch_size, self.assembled = stream, batch_size, assembled

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        loader_worker = 0 if info is None else info.id
        buffers = None if self.assembled is None else FrameBuffers(self.assembled, loader_worker, info is not None)
        steps: list[Step] = []
        sent = 0

        def batch() -> dict[str, Any]:
            if buffers is not None:
                for s in steps:
                    if s.last:
                        buffers.release(loaded(s).frames, sent)
            return pack(steps) | {"loader_worker": loader_worker}

        for step in self.stream.walk(shared_frames=True, alloc=None if buffers is None else buffers.alloc):
            if step.chunk is not None:
                steps.append(step)
            if len(steps) == self.batch_size:
                yield batch()
                steps, sent = [], sent + 1
        if steps:
            yield batch()


def pack_fields(steps: list[Step]) -> dict[str, Any]:
    """``layout`` and ``fields`` of the steps' samples (module docstring), plus ``worker`` and ``episode_id``."""
    chunks = [loaded(s) for s in steps]
    first = chunks[0]
    fields = {dtype: np.stack([d.rows[dtype][s.target] for s, d in zip(steps, chunks)]) for dtype in first.rows}
    routing = np.array([[s.pos, s.visit, newest_frame(d.chunk, s.target)] for s, d in zip(steps, chunks)], np.int64)
    int64 = np.dtype(np.int64).str
    base = fields[int64].shape[1] if int64 in fields else 0
    fields[int64] = np.concatenate([fields[int64], routing], axis=1) if int64 in fields else routing
    layout = first.layout + tuple((name, int64, (), base + k) for k, name in enumerate(("pos", *_ROUTING)))
    return {
        "worker": steps[0].worker,
        "layout": layout,
        "fields": fields,
        "episode_id": [d.chunk.episode_id for d in chunks],
    }


def pack(steps: list[Step]) -> dict[str, Any]:
    """The packed batch of ``steps`` (consecutive steps of one worker, none skipped)."""
    return pack_fields(steps) | {
        "new_visits": [s.visit for s in steps if s.first],
        "new_frames": [loaded(s).frames for s in steps if s.first],
        "release": [s.visit for s in steps if s.last],
    }


def unpack_labels(packed: dict[str, Any], device: torch.device) -> tuple[dict[str, Any], list[int], list[slice]]:
    """(the batch without ``obs``: labels contiguous on ``device``, ``pos`` and ``worker`` on the
    CPU, ``episode_id``; each sample's visit; each sample's context window in its chunk's frames).
    The routing is read on the host, so nothing waits for the device."""
    host_rows = {dtype: torch.from_numpy(g) for dtype, g in packed["fields"].items()}
    host = label_views(host_rows, packed["layout"])
    pos = host.pop("pos").contiguous()
    visits, rels = (host.pop(name).tolist() for name in _ROUTING)
    windows = [context_slice(r, s) for r, s in zip(rels, host["context_stride"].tolist())]
    if device.type != "cpu":
        moved = label_views({d: g.to(device, non_blocking=True) for d, g in host_rows.items()}, packed["layout"])
        host = {name: moved[name] for name in host}
    batch = {name: t.contiguous() for name, t in host.items()}
    return (
        batch | {"pos": pos, "worker": torch.full_like(pos, packed["worker"]), "episode_id": packed["episode_id"]},
        visits,
        windows,
    )


class HostBuffers:
    """Reusable host memory for assembled ``obs``. A buffer is handed out again only once every
    tensor made from it is gone (a weak reference to the numpy view the tensor wraps says so), so
    a loop that holds a batch or two at a time touches no fresh memory per batch: on the CPU,
    page-faulting 48 MB of new memory per batch costs more than cutting the windows."""

    def __init__(self, max_buffers: int = 4):
        self.max_buffers = max_buffers
        self._pool: list[list[Any]] = []  # [buffer, weak reference to the view in use, or None]

    def empty(self, shape: tuple[int, ...]) -> torch.Tensor:
        """An uninitialised uint8 tensor of ``shape``."""
        for entry in self._pool:
            buf, ref = entry
            if buf.shape[1:] == shape[1:] and buf.shape[0] >= shape[0] and (ref is None or ref() is None):
                view = buf[: shape[0]]
                entry[1] = weakref.ref(view)
                return torch.from_numpy(view)
        buf = np.empty(shape, np.uint8)
        if len(self._pool) < self.max_buffers:
            self._pool.append([buf, None])
            return self.empty(shape)
        return torch.from_numpy(buf)


class ChunkAssembler:
    """Consumer side of packed batches: holds live chunks per worker on ``device`` and returns full
    batches (``obs`` uint8 [B, 11, 3, 128, 352] in channels-last memory and every field on
    ``device``, ``pos`` on the CPU for the resume count). Make one per iteration of a loader;
    ``assembled``: the tensor given to the :class:`PackedBatches` of that iteration."""

    def __init__(self, device: torch.device | str | None = None, assembled: torch.Tensor | None = None):
        self.device = torch.device(device or "cpu")
        self.assembled = assembled
        self._live: dict[tuple[int, int], torch.Tensor] = {}
        self._host = HostBuffers() if self.device.type == "cpu" else None
        # Workers' shared frame buffers as received, live and recently released, kept mapped: a
        # worker sends its recycled buffers again (FrameBuffers), and on an accelerator ``_live``
        # holds device copies, not them.
        self._received: dict[tuple[int, int], torch.Tensor] = {}
        self._recent: deque[torch.Tensor] = deque(maxlen=RECENT_BUFFERS)

    @property
    def live_chunks(self) -> int:
        return len(self._live)

    def __call__(self, packed: dict[str, Any]) -> dict[str, Any]:
        w = packed["worker"]
        for v, frames in zip(packed["new_visits"], packed["new_frames"]):
            # Kept as [F, H, W, 3]: the frames' memory order, so each window's frames are contiguous blocks.
            self._live[(w, v)] = frames.to(self.device, non_blocking=True).movedim(-3, -1)
            if frames.is_shared():  # a worker's buffer (not a pinned copy): keep it mapped for its reuse
                self._received[(w, v)] = frames
        batch, visits, slices = unpack_labels(packed, self.device)
        windows = [self._live[(w, v)][window] for v, window in zip(visits, slices)]
        if self._host is None:
            obs = torch.stack(windows)
        else:  # numpy's single-threaded copy: the trainer's thread pool would fight the workers for cores
            obs = self._host.empty((len(windows), *windows[0].shape))
            np.stack([w.numpy() for w in windows], out=obs.numpy())
        batch["obs"] = channels_first(obs)
        for v in packed["release"]:
            del self._live[(w, v)]
            if (w, v) in self._received:
                self._recent.append(self._received.pop((w, v)))
        if self.assembled is not None:
            self.assembled[packed["loader_worker"]] += 1
        return batch
