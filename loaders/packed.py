"""Packed batches: each decoded chunk crosses the worker -> trainer boundary (and PCIe) once; the
11-frame windows are cut where the batch is used.

Why: default collation copies every sample's 11 frames into shared memory, 1.5 MB per sample and
11 copies of each decoded frame; past a few thousand samples/s that copy, not decoding, bounds
the loader, and the same 11x reaches the GPU. A packed batch carries only the frames of chunks
used for the first time in it; :class:`ChunkAssembler`, in the training process and on the
training device, keeps each worker's live chunks until their last use and gathers ``obs`` there.
About (n + 10) / n frames per sample travel instead of 11.

A packed batch (dict), from one worker, consecutive plan positions (gaps only for skipped
samples): ``worker`` int, ``pos`` int64 [B]; ``new_visits`` int64 [V] and ``new_frames`` (V
tensors uint8 [F_v, 3, 128, 352]): chunks first used here; ``visit`` int64 [B] and ``rel`` int64
[B]: each sample's chunk and the index of its newest frame in it; ``release`` int64 [R]: visits
last used here; every label of :func:`loaders.read.make_sample` stacked to [B, ...];
``episode_id`` list[str]. :meth:`ChunkAssembler.__call__` turns it into the batch default
collation would have made from the same samples.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import IterableDataset

from loaders.stream import ShardStream, Step
from schemas.tables import CONTEXT_FRAMES


class PackedBatches(IterableDataset):
    """Packed batches of ``batch_size`` samples over ``stream`` (use with ``DataLoader(batch_size=None)``)."""

    def __init__(self, stream: ShardStream, batch_size: int):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.stream, self.batch_size = stream, batch_size

    def __iter__(self) -> Iterator[dict]:
        steps: list[Step] = []
        new: list[Step] = []
        release: list[int] = []
        for step in self.stream.walk():
            if step.chunk is None:
                continue
            steps.append(step)
            if step.first:
                new.append(step)
            if step.last:
                release.append(step.visit)
            if len(steps) == self.batch_size:
                yield _pack(steps, new, release)
                steps, new, release = [], [], []
        if steps:
            yield _pack(steps, new, release)


def _pack(steps: list[Step], new: list[Step], release: list[int]) -> dict:
    labels = steps[0].chunk.labels.keys()
    batch = {k: torch.stack([s.chunk.labels[k][s.target] for s in steps]) for k in labels}
    batch |= {
        "worker": steps[0].worker, "pos": torch.tensor([s.pos for s in steps]),
        "new_visits": torch.tensor([s.visit for s in new], dtype=torch.int64),
        "new_frames": [s.chunk.frames for s in new],
        "visit": torch.tensor([s.visit for s in steps]),
        "rel": torch.tensor([int(s.chunk.chunk.target_ticks[s.target]) - s.chunk.chunk.first_tick for s in steps]),
        "release": torch.tensor(release, dtype=torch.int64),
        "episode_id": [s.chunk.chunk.episode_id for s in steps],
    }
    return batch


_TRANSPORT = ("new_visits", "new_frames", "visit", "rel", "release")


class ChunkAssembler:
    """Consumer side of packed batches: holds live chunks per worker on ``device`` and returns full
    batches (``obs`` uint8 [B, 11, 3, 128, 352] on ``device``). One per iteration of a loader."""

    def __init__(self, device: torch.device | str | None = None):
        self.device = torch.device(device or "cpu")
        self._live: dict[tuple[int, int], torch.Tensor] = {}

    @property
    def live_chunks(self) -> int:
        return len(self._live)

    def __call__(self, packed: dict) -> dict:
        w = packed["worker"]
        for v, frames in zip(packed["new_visits"].tolist(), packed["new_frames"]):
            self._live[(w, v)] = frames.to(self.device, non_blocking=True)
        first = CONTEXT_FRAMES - 1
        obs = torch.stack([self._live[(w, v)][r - first:r + 1]
                           for v, r in zip(packed["visit"].tolist(), packed["rel"].tolist())])
        for v in packed["release"].tolist():
            del self._live[(w, v)]
        batch = {k: (v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) and k != "pos" else v)
                 for k, v in packed.items() if k not in _TRANSPORT}  # pos stays on the CPU for the resume count
        batch["obs"] = obs
        return batch
