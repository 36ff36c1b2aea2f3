"""``ShardStream``: a torch ``IterableDataset`` of samples from chunk shards (either format).

Each DataLoader worker of each rank follows its own deterministic plan (:mod:`fleetdata.loaders.plan`):
a disjoint share of the epoch, chunks decoded once each and held in a bounded pool. Every sample
carries ``worker`` (the plan slot of this rank it came from) and ``pos`` (its position in that
slot's plan), which is how :class:`fleetdata.loaders.resume.ResumableLoader` knows, in the training
process, exactly what was consumed.

Resume state: ``epoch``, ``consumed`` (plan positions consumed per slot) and ``next_worker`` (the
slot whose batch was due next), plus what it must match (data fingerprint, plan config, rank,
world size, and the worker count once anything was consumed). After ``load_state_dict``, each
worker skips its slot's first ``consumed`` positions without reading them, and DataLoader worker
i takes slot (i + next_worker) mod num_workers: DataLoader hands out batches round-robin from
worker 0, so the resumed loader continues the uninterrupted order batch for batch. Iterated in
the main process (no workers), the stream tracks its own progress (``state_dict`` returns it) and
an iteration that runs to the end moves on to the next epoch. With workers, use
:class:`~fleetdata.loaders.resume.ResumableLoader` (the copies in worker processes cannot report back).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, replace
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import IterableDataset, get_worker_info

from fleetdata.loaders.chunks import ChunkReader
from fleetdata.loaders.config import StreamConfig
from fleetdata.loaders.index import ChunkIndex, ShardReadError, load_index
from fleetdata.loaders.plan import Plan, epoch_length, epoch_plan
from fleetdata.loaders.read import DecodedChunk, decode_chunk, make_sample

log = logging.getLogger(__name__)


class Step(NamedTuple):
    """Position ``pos`` of plan slot ``worker``: target ``target`` of visit ``visit`` (``chunk``
    None when unreadable and skipped); ``first``/``last``: the visit's first/last use."""

    worker: int
    pos: int
    visit: int
    chunk: DecodedChunk | None
    target: int
    first: bool
    last: bool


def loaded(step: Step) -> DecodedChunk:
    """The chunk of a step that was not skipped (the batchers keep only those)."""
    if step.chunk is None:
        raise ValueError(f"plan position {step.pos} of slot {step.worker} was skipped: it has no chunk")
    return step.chunk


def resolve_rank(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """Explicit values win; otherwise torch.distributed's when initialised; otherwise (0, 1)."""
    if rank is None or world_size is None:
        if dist.is_available() and dist.is_initialized():
            rank = dist.get_rank() if rank is None else rank
            world_size = dist.get_world_size() if world_size is None else world_size
        else:
            rank, world_size = rank or 0, world_size or 1
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} not in 0..{world_size - 1}")
    return rank, world_size


def _worker() -> tuple[int, int]:
    info = get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


class ShardStream(IterableDataset[dict[str, Any]]):
    """Samples of ``split`` from ``sources`` (paths or fsspec URLs; see :func:`fleetdata.loaders.index.load_index`)."""

    def __init__(
        self,
        sources: str | Sequence[str],
        split: str = "train",
        *,
        fmt: str | None = None,
        config: StreamConfig = StreamConfig(),
        rank: int | None = None,
        world_size: int | None = None,
    ):
        self.index: ChunkIndex = load_index(sources, split, fmt)
        self.config = config
        self.rank, self.world_size = resolve_rank(rank, world_size)
        self._epoch, self._consumed, self._next = 0, [0], 0
        self.skipped = 0  # samples of unreadable chunks skipped in this process (on_error="skip")

    # --- plan ---

    def plan(self, worker: int = 0, num_workers: int = 1, epoch: int | None = None) -> Plan:
        """The plan of slot ``worker`` of ``num_workers`` on this rank."""
        epoch = self._epoch if epoch is None else epoch
        return epoch_plan(
            self.index, self.config, epoch, self.rank * num_workers + worker, self.world_size * num_workers
        )

    def worker_samples(self, worker: int = 0, num_workers: int = 1) -> int:
        """Samples slot ``worker`` yields per epoch."""
        return epoch_length(self.index, self.config, self.rank * num_workers + worker, self.world_size * num_workers)

    def rank_samples(self, num_workers: int = 1) -> int:
        """Samples this rank yields per epoch."""
        return sum(self.worker_samples(w, num_workers) for w in range(num_workers))

    # --- state ---

    @property
    def epoch(self) -> int:
        return self._epoch

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch; a different epoch than the current one starts from its beginning."""
        if epoch != self._epoch:
            self._epoch, self._consumed, self._next = epoch, [0] * len(self._consumed), 0

    def _plan_key(self) -> str:
        """What fixes the plans besides epoch and slot; on_error changes no order."""
        cfg = json.dumps(asdict(replace(self.config, on_error="raise")), sort_keys=True, default=str)
        return hashlib.sha256(cfg.encode()).hexdigest()[:16]

    def state_dict(self) -> dict[str, Any]:
        return {
            "epoch": self._epoch,
            "consumed": list(self._consumed),
            "next_worker": self._next,
            "num_workers": len(self._consumed),
            "rank": self.rank,
            "world_size": self.world_size,
            "data": self.index.fingerprint(),
            "plan": self._plan_key(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mine = self.state_dict()
        for key in ("rank", "world_size", "data", "plan"):
            if state[key] != mine[key]:
                raise ValueError(f"resume state is for {key}={state[key]!r}, this stream has {mine[key]!r}")
        consumed = [int(c) for c in state["consumed"]]
        if (
            len(consumed) != state["num_workers"]
            or any(c < 0 for c in consumed)
            or not 0 <= state["next_worker"] < len(consumed)
        ):
            raise ValueError(
                f"malformed resume state: consumed={consumed}, num_workers={state['num_workers']}, "
                f"next_worker={state['next_worker']}"
            )
        self._epoch, self._consumed, self._next = int(state["epoch"]), consumed, int(state["next_worker"])

    # --- iteration ---

    def walk(self, shared_frames: bool = False, alloc: Callable[[int], torch.Tensor] | None = None) -> Iterator[Step]:
        """The calling worker's plan from its resume position, chunks loaded on first use and
        released after their last; the base of :meth:`__iter__` and :class:`fleetdata.loaders.packed.PackedBatches`.
        ``shared_frames``: in a DataLoader worker, decode frames into shared memory (they will be sent);
        ``alloc``: decode into the buffers it hands out instead (see :func:`fleetdata.loaders.read.decode_chunk`)."""
        worker, num_workers = _worker()
        if len(self._consumed) != num_workers:
            if any(self._consumed):
                raise ValueError(
                    f"resume state was saved with {len(self._consumed)} DataLoader worker(s), "
                    f"this loader has {num_workers}: resume with the same num_workers"
                )
            self._consumed, self._next = [0] * num_workers, 0
        slot = (worker + self._next) % num_workers
        plan = self.plan(slot, num_workers)
        start = self._consumed[slot]
        in_process = get_worker_info() is None
        remaining = np.bincount(plan.visit[start:], minlength=len(plan.visit_chunk))
        live: dict[int, DecodedChunk | None] = {}  # None: unreadable, skipped
        reader = ChunkReader(self.index)
        try:
            for pos in range(start, len(plan)):
                v = int(plan.visit[pos])
                first = v not in live
                if first:
                    live[v] = self._load(reader, int(plan.visit_chunk[v]), shared_frames and not in_process, alloc)
                remaining[v] -= 1
                last = remaining[v] == 0
                chunk = live.pop(v) if last else live[v]  # released after its last use: the pool stays bounded
                if in_process:
                    self._consumed[0] = pos + 1
                if chunk is None:
                    self.skipped += 1
                yield Step(slot, pos, v, chunk, int(plan.target[pos]), first, last)
        finally:
            reader.close()
        if in_process:  # ran to the end: the next iteration is the next epoch
            self._epoch, self._consumed = self._epoch + 1, [0]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for step in self.walk():
            if step.chunk is not None:
                sample = make_sample(step.chunk, step.target)
                sample["worker"] = torch.tensor(step.worker)
                sample["pos"] = torch.tensor(step.pos)
                yield sample

    def _load(
        self, reader: ChunkReader, i: int, shared: bool, alloc: Callable[[int], torch.Tensor] | None
    ) -> DecodedChunk | None:
        try:
            return decode_chunk(reader.read(i), self.index.shards[self.index.shard[i]].url, shared, alloc)
        except ShardReadError as exc:
            if self.config.on_error == "raise":
                raise
            log.warning("skipping unreadable chunk: %s", exc)
            return None
