"""Deterministic sample order: which samples one worker yields in an epoch, and in which order.

Everything here is a pure function of (index, config, epoch, slot), so any process can recompute
any worker's plan and a resume state is only (epoch, samples consumed per worker).

A *slot* is one DataLoader worker of one rank: ``slot = rank * num_workers + worker`` of
``K = world_size * num_workers``.

Epoch mode (no mixing weights):

1. order: shards permuted by rng(seed, epoch), chunks permuted within each shard (a worker reads
   one shard at a time, chunks in random order); unshuffled, index order.
2. the epoch's samples are the chunks' targets in that order; slot k takes the contiguous span
   [floor(kN/K), floor((k+1)N/K)) (``drop_remainder``: k*floor(N/K) + [0, floor(N/K))). Spans
   partition the epoch, so no sample is yielded twice or lost; only the chunks at span ends are
   shared (decoded by both neighbours).
3. pool: the slot's chunks enter a pool of ``pool_size`` chunks in order (at the start one more
   per 8 draws, so the first batch waits for a few decodes, not a full pool); each step draws a
   pooled chunk at random and yields one of its remaining targets at random; an exhausted chunk
   leaves and the next enters. Each chunk (a *visit*) is decoded once, on first use, and at most
   ``pool_size`` are held. Unshuffled, chunks and targets go in order.

Mixing mode: group g (a dataset or embodiment id with weight w_g > 0, p_g = w_g / sum w) has an
endless stream per slot: its group-epochs 0, 1, ... are each the epoch-mode plan of the group's
chunks seeded by (seed, g, group-epoch), with pool size max(1, round(buffer_chunks * p_g)).
Epoch e of a slot is L draws of a group from p (rng(seed, e, slot)); the j-th draw of g yields
the next sample of g's stream. Streams continue across epochs: g's position at the start of
epoch e is the number of draws of g in epochs 0..e-1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetdata.loaders.config import MixConfig, StreamConfig
from fleetdata.loaders.index import ChunkIndex

_ORDER, _POOL, _MIX, _GROUP = 0, 1, 2, 3  # rng stream salts
_RAMP_DRAWS = 8  # the pool grows by one chunk per 8 draws: the first batch waits for a few decodes, not a full pool


@dataclass(frozen=True, eq=False)
class Plan:
    """Sample i of the epoch is target ``target[i]`` of chunk ``visit_chunk[visit[i]]``."""

    visit_chunk: np.ndarray  # int64 [V]: index chunk of each visit
    visit: np.ndarray  # int64 [L]
    target: np.ndarray  # int32 [L]: position among the chunk's targets

    def __len__(self) -> int:
        return len(self.visit)


def span(n: int, slot: int, n_slots: int, drop_remainder: bool) -> tuple[int, int]:
    """Slot ``slot``'s share [start, end) of ``n`` samples."""
    if drop_remainder:
        each = n // n_slots
        return slot * each, (slot + 1) * each
    return slot * n // n_slots, (slot + 1) * n // n_slots


def chunk_order(index: ChunkIndex, chunks: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    """``chunks`` (index ids) in epoch order: grouped by permuted shard, random within a shard."""
    if rng is None:
        return chunks
    shard_rank = rng.permutation(len(index.shards))
    return chunks[np.lexsort((rng.random(len(chunks)), shard_rank[index.shard[chunks]]))]


def span_pieces(
    order: np.ndarray, n_targets: np.ndarray, start: int, end: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(chunk, t0, t1) of the chunks of ``order`` overlapping samples [start, end): targets
    [t0, t1) of each. ``n_targets`` is per entry of ``order``."""
    cum = np.concatenate([[0], np.cumsum(n_targets, dtype=np.int64)])
    first = int(np.searchsorted(cum, start, side="right")) - 1
    last = int(np.searchsorted(cum, end, side="left"))
    j = np.arange(max(first, 0), min(last, len(order)))
    t0 = np.maximum(start - cum[j], 0)
    t1 = np.minimum(end - cum[j], n_targets[j])
    keep = t1 > t0
    return order[j[keep]].astype(np.int64), t0[keep], t1[keep]


def pool_plan(
    chunks: np.ndarray, t0: np.ndarray, t1: np.ndarray, pool_size: int, rng: np.random.Generator | None
) -> Plan:
    """Plan drawing from a pool of ``pool_size`` chunks (module docstring, step 3)."""
    counts = t1 - t0
    if rng is None:
        visit = np.repeat(np.arange(len(chunks)), counts)
        target = np.arange(len(visit)) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(t0, counts)
        return Plan(chunks, visit, target.astype(np.int32))
    n = int(counts.sum())
    visit, target = np.empty(n, np.int64), np.empty(n, np.int32)
    u = rng.random(n)
    pool: list[list[Any]] = []  # [visit, shuffled targets, next]
    nxt = 0
    for i in range(n):
        while len(pool) < min(pool_size, 1 + i // _RAMP_DRAWS) and nxt < len(chunks):
            pool.append([nxt, (t0[nxt] + rng.permutation(int(counts[nxt]))).tolist(), 0])
            nxt += 1
        j = int(u[i] * len(pool))
        entry = pool[j]
        visit[i], target[i] = entry[0], entry[1][entry[2]]
        entry[2] += 1
        if entry[2] == len(entry[1]):
            pool[j] = pool[-1]
            pool.pop()
    return Plan(chunks, visit, target)


def _subset_plan(
    index: ChunkIndex,
    chunks: np.ndarray,
    key: tuple[int, ...],
    slot: int,
    n_slots: int,
    pool_size: int,
    cfg: StreamConfig,
) -> Plan:
    """Epoch-mode plan of slot ``slot`` over ``chunks``, seeded by ``key``."""
    order_rng = np.random.default_rng([cfg.seed, _ORDER, *key]) if cfg.shuffle else None
    pool_rng = np.random.default_rng([cfg.seed, _POOL, *key, slot]) if cfg.shuffle else None
    order = chunk_order(index, chunks, order_rng)
    n = index.n_targets[order]
    start, end = span(int(n.sum()), slot, n_slots, cfg.drop_remainder)
    return pool_plan(*span_pieces(order, n, start, end), pool_size, pool_rng)


def _concat(plans: list[Plan]) -> Plan:
    if not plans:
        return Plan(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int32))
    offsets = np.cumsum([0] + [len(p.visit_chunk) for p in plans[:-1]])
    return Plan(
        np.concatenate([p.visit_chunk for p in plans]),
        np.concatenate([p.visit + o for p, o in zip(plans, offsets)]),
        np.concatenate([p.target for p in plans]),
    )


def _take(plan: Plan, start: int, stop: int) -> Plan:
    return Plan(plan.visit_chunk, plan.visit[start:stop], plan.target[start:stop])


def mix_groups(index: ChunkIndex, mix: MixConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(group ids, probabilities, group id per chunk) of the mixing config; checks the ids exist."""
    gid = index.dataset_id if mix.by == "dataset" else index.embodiment_id
    ids = np.array(sorted(g for g, w in mix.weights.items() if w > 0), np.int64)
    missing = sorted(set(ids.tolist()) - set(np.unique(gid).tolist()))
    if missing:
        raise ValueError(
            f"mixing weights name {mix.by} id(s) {missing} absent from the data "
            f"(present: {sorted(np.unique(gid).tolist())})"
        )
    w = np.array([mix.weights[int(g)] for g in ids], np.float64)
    return ids, w / w.sum(), gid


def epoch_length(index: ChunkIndex, cfg: StreamConfig, slot: int, n_slots: int) -> int:
    """Number of samples slot ``slot`` yields per epoch."""
    if cfg.mix is None:
        n = index.n_samples
    else:
        ids, _, gid = mix_groups(index, cfg.mix)
        n = cfg.mix.samples_per_epoch or int(index.n_targets[np.isin(gid, ids)].sum())
    start, end = span(n, slot, n_slots, cfg.drop_remainder)
    return end - start


def epoch_plan(index: ChunkIndex, cfg: StreamConfig, epoch: int, slot: int, n_slots: int) -> Plan:
    """The samples slot ``slot`` of ``n_slots`` yields in ``epoch``, in order (module docstring)."""
    if not 0 <= slot < n_slots:
        raise ValueError(f"slot {slot} not in 0..{n_slots - 1}")
    if cfg.mix is None:
        return _subset_plan(index, np.arange(index.n_chunks), (epoch,), slot, n_slots, cfg.buffer_chunks, cfg)
    ids, p, gid = mix_groups(index, cfg.mix)
    length = epoch_length(index, cfg, slot, n_slots)

    def draws(e: int) -> np.ndarray:
        return np.random.default_rng([cfg.seed, _MIX, e, slot]).choice(len(ids), size=length, p=p)

    base = sum((np.bincount(draws(e), minlength=len(ids)) for e in range(epoch)), np.zeros(len(ids), np.int64))
    now = draws(epoch)
    parts: list[Plan] = []
    where: list[np.ndarray] = []
    for g, group in enumerate(ids.tolist()):
        chunks = np.flatnonzero(gid == group)
        start, end = span(int(index.n_targets[chunks].sum()), slot, n_slots, cfg.drop_remainder)
        per_epoch = end - start
        if per_epoch == 0:
            raise ValueError(f"{cfg.mix.by} {group} has too few samples for {n_slots} workers in all")
        take = np.flatnonzero(now == g)
        if not len(take):
            continue
        first, last = int(base[g]), int(base[g]) + len(take)
        pool = max(1, round(cfg.buffer_chunks * p[g]))
        stream = _concat(
            [
                _subset_plan(index, chunks, (_GROUP, group, ge), slot, n_slots, pool, cfg)
                for ge in range(first // per_epoch, (last - 1) // per_epoch + 1)
            ]
        )
        off = (first // per_epoch) * per_epoch
        parts.append(_take(stream, first - off, last - off))
        where.append(take)
    merged = _concat(parts)
    visit, target = np.empty(length, np.int64), np.empty(length, np.int32)
    at = 0
    for part, take in zip(parts, where):
        visit[take] = merged.visit[at : at + len(take)]
        target[take] = merged.target[at : at + len(take)]
        at += len(take)
    return Plan(merged.visit_chunk, visit, target)
