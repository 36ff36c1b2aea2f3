"""Worker-assembled batches, for training on the CPU: each DataLoader worker cuts its batch's
11-frame windows (:func:`fleetdata.loaders.chunks.context_window`) straight into a shared-memory ``obs``
buffer that is recycled once the training loop has dropped the batch, so the training process
copies no pixels at all.

Why (against :mod:`fleetdata.loaders.packed`, which suits accelerators: there each decoded frame crosses
PCIe once and the windows are cut on the device): on the CPU the windows must be cut in host
memory somewhere, and the training process is one process while the workers are many; cutting
them in the workers keeps the trainer's share of the work small. Fresh shared memory per batch
would cost a page fault per 4 KiB page on both sides (default collation's 2 ms per sample
measured here); recycled buffers stay mapped on both sides.

A batch (dict), from one worker: its ``obs`` uint8 [B, 11, 128, 352, 3] are the first B rows of
shared buffer ``buffer`` of DataLoader worker ``loader_worker`` (-1: not recycled), and
``worker``, ``layout``, ``fields``, ``episode_id`` as in :func:`fleetdata.loaders.packed.pack_fields`.
``obs`` holds the buffer itself the first time it is sent (and always when not recycled), None
afterwards: :class:`BatchReceiver` keeps every buffer it was sent, so a recycled buffer crosses
processes once (each tensor sent costs a socket handshake to pass its file descriptor: measured
at 1 to 3 ms of the training process per batch on 2 busy cores). ``free`` (int8 [num_workers, MAX_BATCH_BUFFERS],
shared, zeros) is the return channel: :class:`BatchReceiver` sets ``free[w, k] = 1`` once no
tensor of the batch delivered from buffer k is left; the worker sets it back to 0 when it takes
the buffer again. Nothing waits: with no buffer free, a worker makes a new one (an untracked one
past ``MAX_BATCH_BUFFERS``).
"""

from __future__ import annotations

import weakref
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from fleetdata.loaders.chunks import context_window
from fleetdata.loaders.packed import FrameBuffers, pack_fields, unpack_labels
from fleetdata.loaders.read import channels_first, new_frames
from fleetdata.loaders.stream import ShardStream, Step, loaded
from fleetdata.schemas.tables import CONTEXT_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH

MAX_BATCH_BUFFERS = 8  # per worker: prefetched batches, the one being filled and those the loop holds


class BatchBuffers:
    """Worker side: recycled shared ``obs`` buffers (module docstring)."""

    def __init__(self, free: torch.Tensor, worker: int, shared: bool):
        self.free, self.worker, self.shared = free, worker, shared
        self._buffers: list[torch.Tensor] = []

    def take(self, n: int) -> tuple[int, torch.Tensor]:
        """(buffer id or -1, view) of a uint8 [n, 11, 128, 352, 3] buffer."""
        row = self.free[self.worker]
        for k, buf in enumerate(self._buffers):
            if row[k] == 1 and buf.shape[0] >= n:
                row[k] = 0
                return k, buf[:n]
        buf = new_frames((n, CONTEXT_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH, 3), self.shared)
        if len(self._buffers) == row.numel():
            return -1, buf
        self._buffers.append(buf)
        return len(self._buffers) - 1, buf


class WorkerBatches(IterableDataset[dict[str, Any]]):
    """Batches of ``batch_size`` samples over ``stream``, windows cut in the worker
    (use with ``DataLoader(batch_size=None, collate_fn=as_sent)`` and a :class:`BatchReceiver`)."""

    def __init__(self, stream: ShardStream, batch_size: int, free: torch.Tensor):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.stream, self.batch_size, self.free = stream, batch_size, free

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        loader_worker = 0 if info is None else info.id
        cut = torch.zeros(1, dtype=torch.int64)  # batches cut so far: their chunks' last uses are done
        frames = FrameBuffers(cut, 0, shared=False)  # private: frames never leave this worker
        buffers = BatchBuffers(self.free, loader_worker, info is not None)
        steps: list[Step] = []
        sent: set[int] = set()  # recycled buffers the receiver holds already

        def batch() -> dict[str, Any]:
            k, obs = buffers.take(len(steps))
            fresh = k < 0 or k not in sent
            sent.add(k)
            out = obs.numpy()
            for i, s in enumerate(steps):
                d = loaded(s)
                window = context_window(d.chunk, s.target)
                # Back to [11, H, W, 3], the frames' memory order: contiguous frames to copy.
                np.copyto(out[i], d.frames.numpy()[window].transpose(0, 2, 3, 1))
                if s.last:
                    frames.release(d.frames, int(cut[0]))
            cut[0] += 1
            return pack_fields(steps) | {"obs": obs if fresh else None, "buffer": k, "loader_worker": loader_worker}

        for step in self.stream.walk(alloc=frames.alloc):
            if step.chunk is not None:
                steps.append(step)
            if len(steps) == self.batch_size:
                yield batch()
                steps = []
        if steps:
            yield batch()


class BatchReceiver:
    """Training-process side: turns worker batches into the loader's batches (``obs`` uint8
    [B, 11, 3, 128, 352] in channels-last memory, labels on ``device``) and returns each ``obs``
    buffer to its worker once the loop holds no tensor of it. Make one per loader iteration."""

    def __init__(self, device: torch.device | str | None, free: torch.Tensor):
        self.device, self.free = torch.device(device or "cpu"), free
        self._mapped: dict[tuple[int, int], torch.Tensor] = {}  # every recycled buffer sent: each is sent once
        self._lent: list[tuple[int, int, weakref.ref[np.ndarray]]] = []

    def _reclaim(self) -> None:
        still = []
        for w, k, ref in self._lent:
            if ref() is None:
                self.free[w, k] = 1
            else:
                still.append((w, k, ref))
        self._lent = still

    def __call__(self, sent: dict[str, Any]) -> dict[str, Any]:
        self._reclaim()
        batch, _, _ = unpack_labels(sent, self.device)
        w, k, obs = sent["loader_worker"], sent["buffer"], sent["obs"]
        if obs is None:
            obs = self._mapped[(w, k)][: len(batch["pos"])]
        elif k >= 0:
            self._mapped[(w, k)] = obs  # sent whole: a new buffer is made at its first batch's size
        if self.device.type != "cpu":
            batch["obs"] = channels_first(obs.to(self.device))
            if k >= 0:
                self.free[w, k] = 1  # copied off the host buffer already (pageable memory copies synchronously)
            return batch
        if k >= 0:
            view = obs.numpy()  # what the loop's tensors keep alive: its weak reference says when they are gone
            self._lent.append((w, k, weakref.ref(view)))
            obs = torch.from_numpy(view)
        batch["obs"] = channels_first(obs)
        return batch
