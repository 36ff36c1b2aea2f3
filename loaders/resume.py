"""``ResumableLoader``: a DataLoader over a :class:`~fleetdata.loaders.stream.ShardStream` that records, in the
training process, what the loop has actually received, so a checkpoint resumes mid-epoch exactly.

Each batch comes from one worker and holds consecutive positions of one plan slot (tags
``worker`` and ``pos``); after the loop receives a batch from slot w, ``consumed[w]`` is its last
``pos`` + 1 and the next batch is due from slot w + 1. Batches prefetched but not yet received
are not counted, so they are produced again after a resume. ``state_dict()`` = (epoch, consumed
per slot, next slot) plus what it must match; ``load_state_dict`` then ``iter`` yields exactly
the batches, in the order, that the uninterrupted loop would have received (the order relies on
DataLoader's default ``in_order=True``; without it the same batches come, interleaved
differently). An iteration that runs to the end advances the epoch; one that is abandoned
(``break``) continues where it stopped on the next ``iter``. Workers are started per iteration
(they receive the state when they start), so ``persistent_workers`` is not supported;
``drop_last`` is not either (a dropped tail would be consumed but never seen).

Transport (``transport``): ``"chunks"`` moves each decoded chunk from a worker once and cuts the
windows in this process on ``device`` (:mod:`fleetdata.loaders.packed`: for accelerators, where each frame
then crosses PCIe once); ``"batches"`` cuts the windows in the workers into recycled shared
buffers (:mod:`fleetdata.loaders.batches`: for the CPU, where the one training process would otherwise do
all the copying); ``"samples"`` uses default collation of samples (each sample's 11 frames
copied, into fresh shared memory per batch: the reference). ``"auto"`` (default): ``batches`` on
a CPU ``device``, else ``chunks``. All give the same batches: every sample field stacked,
``episode_id`` a list.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader

from fleetdata.loaders.batches import MAX_BATCH_BUFFERS, BatchReceiver, WorkerBatches
from fleetdata.loaders.packed import ChunkAssembler, PackedBatches, as_sent
from fleetdata.loaders.stream import ShardStream

_UNSUPPORTED = ("persistent_workers", "drop_last", "sampler", "batch_sampler", "shuffle")
_TAGS = ("worker", "pos")  # provenance, kept on the CPU
TRANSPORTS = ("auto", "chunks", "batches", "samples")


class ResumableLoader:
    """``DataLoader(dataset, batch_size, num_workers=..., **kwargs)`` with exact resume.

    ``skipped`` counts samples of unreadable chunks the workers skipped (``on_error="skip"``),
    worked out from the gaps in the positions received.
    """

    def __init__(
        self,
        dataset: ShardStream,
        batch_size: int = 32,
        *,
        num_workers: int = 0,
        transport: str = "auto",
        device: torch.device | str | None = None,
        **kwargs: Any,
    ):
        if transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
        self.device = torch.device(device or "cpu")
        if transport == "auto":
            transport = "batches" if self.device.type == "cpu" else "chunks"
        bad = [k for k in _UNSUPPORTED if k in kwargs] + (
            [f"collate_fn with transport={transport!r}"] if transport != "samples" and "collate_fn" in kwargs else []
        )
        if bad:
            raise ValueError(f"ResumableLoader does not support {', '.join(bad)}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.dataset, self.batch_size, self.num_workers, self.kwargs = dataset, batch_size, num_workers, kwargs
        self.transport = transport
        self._workers = max(num_workers, 1)
        self._epoch, self._consumed, self._next = dataset.epoch, [0] * self._workers, 0
        self.skipped = 0

    @property
    def epoch(self) -> int:
        return self._epoch

    def state_dict(self) -> dict[str, Any]:
        return self.dataset.state_dict() | {
            "epoch": self._epoch,
            "consumed": list(self._consumed),
            "next_worker": self._next,
            "num_workers": self._workers,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.dataset.load_state_dict(state)  # validates it against the data, plan and ranks
        if state["num_workers"] != self._workers and any(state["consumed"]):
            raise ValueError(
                f"resume state was saved with {state['num_workers']} worker(s), this loader has "
                f"{self._workers}: resume with the same num_workers"
            )
        same = state["num_workers"] == self._workers
        self._epoch = int(state["epoch"])
        self._consumed = [int(c) for c in state["consumed"]] if same else [0] * self._workers
        self._next = int(state["next_worker"]) if same else 0

    def __len__(self) -> int:
        """Batches per epoch on this rank (each worker's last batch may be partial)."""
        return sum(-(-self.dataset.worker_samples(w, self._workers) // self.batch_size) for w in range(self._workers))

    def _batches(self) -> Iterator[dict[str, Any]]:
        if self.transport == "chunks":
            assembled = torch.zeros(self._workers, dtype=torch.int64).share_memory_()  # type: ignore[no-untyped-call]  # unannotated in torch
            loader = DataLoader(
                PackedBatches(self.dataset, self.batch_size, assembled),
                batch_size=None,
                num_workers=self.num_workers,
                collate_fn=as_sent,  # type: ignore[arg-type]  # torch types it per list; batch_size=None: per item
                **self.kwargs,
            )
            return map(ChunkAssembler(self.device, assembled), loader)
        if self.transport == "batches":
            free = torch.zeros((self._workers, MAX_BATCH_BUFFERS), dtype=torch.int8).share_memory_()  # type: ignore[no-untyped-call]  # unannotated in torch
            loader = DataLoader(
                WorkerBatches(self.dataset, self.batch_size, free),
                batch_size=None,
                num_workers=self.num_workers,
                collate_fn=as_sent,  # type: ignore[arg-type]  # torch types it per list; batch_size=None: per item
                **self.kwargs,
            )
            return map(BatchReceiver(self.device, free), loader)
        loader = DataLoader(self.dataset, batch_size=self.batch_size, num_workers=self.num_workers, **self.kwargs)
        return (
            {
                k: v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) and k not in _TAGS else v
                for k, v in batch.items()
            }
            for batch in loader
        )

    def __iter__(self) -> Iterator[dict[str, Any]]:
        self.dataset.load_state_dict(self.state_dict())
        for batch in self._batches():
            slot = int(torch.as_tensor(batch["worker"]).reshape(-1)[0])
            pos = torch.as_tensor(batch["pos"]).reshape(-1)
            end = int(pos.max()) + 1
            self.skipped += end - self._consumed[slot] - len(pos)
            self._consumed[slot] = end
            self._next = (slot + 1) % self._workers
            yield batch
        for w in range(self._workers):  # skipped chunks at a slot's very end left no gap to see
            self.skipped += self.dataset.worker_samples(w, self._workers) - self._consumed[w]
        self._epoch, self._consumed, self._next = self._epoch + 1, [0] * self._workers, 0
