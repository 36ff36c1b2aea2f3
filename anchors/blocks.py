"""Row blocks of a data set and the per-block passes of the constrained K-means.

A data set is seen as consecutive row blocks of a 2-D float array (n_rows, n_cols): feature
rows (N, F) for the clustering, or a trajectory array (N, T, 3) viewed as (N, 3T).
``NumpyBlocks`` slices an in-memory array into blocks of ``chunk_size`` rows; ``DaskBlocks``
uses the row chunks of a dask array and runs every block as one dask task (threads locally, or
the active dask.distributed client); ``ClusterBlocks`` holds each block in a cluster worker's
memory (a future) and runs every pass as one task per block there. All hand the same block
functions the same rows, and the driver merges block results in block order, so they give
bitwise-identical results for the same blocks (dask row chunks equal to ``chunk_size``).

Besides ``map`` (results back to the driver), ``keep`` leaves each block's result where it was
computed (this process's memory, or the worker's) and ``pull`` brings back a small function of
kept results: an assignment keeps every block's scan state (``BlockState``) with the block and
the driver only sees per-block summaries, so nothing N-sized is gathered or concatenated per pass.

Block functions:
- ``scan_block``: squared distances to the centres minus prices, per-row best cluster, and the
  "active" rows (those a price move within the given per-cluster radius could reassign) with
  their ``n_cand`` cheapest clusters and their rows; the rest is summarised per cluster
  (count, cost, slack) and the feature sums come along, so a Lloyd iteration needs one pass.
- ``rescan_block``: the same scan at a wider radius, computing distances only to the clusters
  whose radius grew.
- ``sum_block``: per-cluster sums of all columns and counts for given labels.
Memory per block is O(chunk_size x K); nothing N x K is ever built.
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, ContextManager, Sequence

import numpy as np
import scipy.sparse as sp
from threadpoolctl import ThreadpoolController

DEFAULT_CHUNK_SIZE = 65_536  # rows per block (one dask task, one thread-pool job)
SUBCHUNK = 4_096  # rows per piece inside a block, sized for the CPU cache


@functools.cache
def _thread_pools() -> ThreadpoolController:
    """This process's thread-pool libraries, inspected once. ``threadpool_limits`` inspects every
    loaded library on each call: 10 ms in a process with the pipeline's libraries loaded, 56 calls
    per anchors fit, which made it 3.4x slower (0.80 s against 0.23 s). scikit-learn keeps one
    controller per process for the same reason (``sklearn.utils.fixes``). The BLAS the block
    passes use is numpy's, loaded with numpy, so it is there before the first pass."""
    return ThreadpoolController()


def one_blas_thread() -> ContextManager:
    """A context in which BLAS runs on one thread (the block passes supply the parallelism)."""
    return _thread_pools().limit(limits=1, user_api="blas")


def label_dtype(k: int) -> np.dtype:
    """Smallest signed integer dtype that holds cluster ids 0..k-1."""
    return np.dtype(np.int16) if k <= np.iinfo(np.int16).max else np.dtype(np.int32)


@dataclass(frozen=True)
class ActiveRows:
    """Rows of one block that the sparse solver treats as free.

    idx (n_a,) block-local row indices; cand (n_a, m) their m cheapest clusters (unordered);
    vals (n_a, m) the shifted costs s_ij of those; floor (n_a,) a lower bound on v_ik for every
    cluster k not in cand (inf when m == K); x (n_a, F) the rows themselves.
    """

    idx: np.ndarray
    cand: np.ndarray
    vals: np.ndarray
    floor: np.ndarray
    x: np.ndarray


@dataclass(frozen=True)
class Interior:
    """Per best cluster over a block's interior rows: counts (K,), cost (sum of s_i,b) and
    excess (K,): the smallest slack z_i (inf when none or when every row is active)."""

    counts: np.ndarray
    cost: float
    excess: np.ndarray


@dataclass(frozen=True)
class BlockScan:
    """Result of ``scan_block`` for one block of n feature rows x_i (F,) against K centres
    mu_j, prices p0 and radius R.

    Costs are "shifted": s_ij = ||x_i - mu_j||^2 - ||x_i||^2 (a per-row constant changes no
    decision and saves a pass); v_ij = s_ij - p0_j; b(i) = argmin_j v_ij (lowest index on ties).
    best (n,) b(i); w1 (n,) v_ib; zmin (n,) min_{k != b} (v_ik - R_k) (-inf when every row is
    active). A row is "interior" when z_i = zmin_i - v_ib - R_b > 0: no price move with
    |delta_j| <= R_j can make another cluster as cheap. The others are in ``active``.
    interior: their summary; sq_total: sum_i ||x_i||^2 (None unless asked for); sums (K, F):
    sum of x_i per best cluster over all rows or, when the scan was given hint labels h, that
    sum minus the same sum per h (so that the caller updates the sums it had for h by the few
    rows whose best differs).
    """

    best: np.ndarray
    w1: np.ndarray
    zmin: np.ndarray
    interior: Interior
    sq_total: float | None
    sums: np.ndarray
    active: ActiveRows


def _piece64(rows: np.ndarray) -> np.ndarray:
    """A piece of rows as C-contiguous float64. One memory layout for every caller (numpy view
    or dask chunk): numpy's reductions pick their loops by layout, and identical inputs must
    give bitwise-identical results. Converting per piece, not per block, keeps the float64
    copy of float32 rows in cache (float32 -> float64 is exact: the same values either way)."""
    return np.ascontiguousarray(rows, dtype=np.float64)


def check_finite(rows: np.ndarray, offset: int = 0) -> None:
    """Raise ValueError naming the first row that holds NaN or inf."""
    bad = ~np.isfinite(rows).all(axis=1)
    if bad.any():
        raise ValueError(f"input holds NaN or inf (first at row {offset + int(np.argmax(bad))})")


def _first_argmin(w: np.ndarray, wmin: np.ndarray) -> np.ndarray:
    """Lowest row index k with w[k, i] == wmin[i], per column i of a (K, n) array."""
    out = np.empty(w.shape[1], dtype=np.intp)
    # argmin along axis 0 of a (K, n) array is strided and slow in numpy; K row compares
    # (last to first, so the lowest index wins) are contiguous and faster.
    for k in range(w.shape[0] - 1, -1, -1):
        out[w[k] == wmin] = k
    return out


def _values(x: np.ndarray, centers: np.ndarray, prices: np.ndarray) -> np.ndarray:
    """(K, n) values v_ij = ||mu_j||^2 - 2 x_i.mu_j - p_j, cluster-major so that reductions
    over clusters are contiguous; scaling by -2 is exact, so one GEMM and one add give it."""
    w = (-2.0 * centers) @ x.T
    w += (np.einsum("ij,ij->i", centers, centers) - prices)[:, None]
    return w


def _candidates(wa: np.ndarray, n_cand: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """m cheapest clusters of each row of wa (n_a, K), their values, and the next value."""
    n_a, k = wa.shape
    m = min(n_cand, k)
    if m < k:
        part = np.argpartition(wa, m, axis=1)
        cand = part[:, :m]
        floor = wa[np.arange(n_a), part[:, m]]
    else:
        cand = np.broadcast_to(np.arange(k), (n_a, k)).copy()
        floor = np.full(n_a, np.inf)
    return cand, np.take_along_axis(wa, cand, axis=1), floor


def _active_rows(x: np.ndarray, idx: np.ndarray, wa: np.ndarray, prices: np.ndarray, n_cand: int, k: int) -> ActiveRows:
    cand, vals, floor = _candidates(wa, n_cand)
    x_act = _piece64(x[idx])
    return ActiveRows(idx=idx, cand=cand.astype(label_dtype(k)), vals=vals + prices[cand], floor=floor, x=x_act)


def _best(w: np.ndarray, w1: np.ndarray, hint: np.ndarray | None) -> np.ndarray:
    """A cluster attaining the column minimum w1 of w (K, n): the lowest index, or the hint
    where the hint attains it. Interior rows have a unique minimum, so this only picks among
    ties of active rows, which the solver settles anyway; checking a hint is one gather."""
    if hint is None:
        return _first_argmin(w, w1)
    best = hint.astype(np.intp)
    miss = np.flatnonzero(w[best, np.arange(w.shape[1])] != w1)
    if miss.size:
        best[miss] = _first_argmin(w[:, miss], w1[miss])
    return best


def _scan_piece(
    x: np.ndarray, centers: np.ndarray, prices: np.ndarray, radius: np.ndarray | None, hint: np.ndarray | None
) -> tuple:
    """best, w1, zmin, active indices and their values (n_a, K) for one cache-sized piece."""
    n, k = x.shape[0], centers.shape[0]
    w = _values(x, centers, prices)
    w1 = w.min(axis=0)
    best = _best(w, w1, hint)
    if radius is None or k == 1:
        zmin = np.full(n, -np.inf if radius is None else np.inf)
        act = np.flatnonzero(zmin <= w1)
        return best, w1, zmin, act, w[:, act].T
    # min_k (v_ik - R_k) = min_k (v_ik - e_k) - r0 with r0 = min R: only the clusters with a
    # radius above the floor (usually few) need their row shifted.
    r0 = float(radius.min())
    extra = radius - r0
    wide = np.flatnonzero(extra > 0)
    cols = np.arange(n)
    w[wide] -= extra[wide, None]
    w[best, cols] = np.inf
    zmin = w.min(axis=0) - r0
    act = np.flatnonzero(zmin - w1 - radius[best] <= 0.0)
    wa = w[:, act].T
    wa[:, wide] += extra[wide]  # an ulp of rounding here is far inside the certificate's slack
    wa[np.arange(act.size), best[act]] = w1[act]
    return best, w1, zmin, act, wa


def _interior(
    best: np.ndarray,
    w1: np.ndarray,
    zmin: np.ndarray,
    is_active: np.ndarray,
    prices: np.ndarray,
    radius: np.ndarray | None,
) -> Interior:
    k = prices.shape[0]
    inner = ~is_active
    ib = best[inner].astype(np.intp)
    excess = np.full(k, np.inf)
    if radius is not None:
        np.minimum.at(excess, ib, zmin[inner] - w1[inner] - radius[ib])
    return Interior(
        counts=np.bincount(ib, minlength=k).astype(np.int64), cost=float((w1[inner] + prices[ib]).sum()), excess=excess
    )


def scan_block(
    rows: np.ndarray,
    offset: int,
    hint: np.ndarray | None,
    centers: np.ndarray,
    prices: np.ndarray,
    radius: np.ndarray | None,
    n_cand: int,
    validate: bool,
    want_sq: bool,
) -> BlockScan:
    """Scan one block of feature rows (n, F), global first row ``offset``, against ``centers``
    (K, F) with prices (K,) and radius (K,) (None: every row active). hint (n,): labels of
    these rows from the previous scan, or None. ``validate`` checks the rows for NaN/inf first;
    ``want_sq`` asks for sum ||x||^2 (a constant of the rows, so callers keep it). Works in
    pieces of ``SUBCHUNK`` rows so the (K, piece) value matrix stays in cache. See
    ``BlockScan`` for the outputs.
    """
    if validate:
        check_finite(rows, offset)
    x = rows
    n, k = x.shape[0], centers.shape[0]
    best = np.empty(n, dtype=label_dtype(k))
    w1 = np.empty(n)
    zmin = np.empty(n)
    idx_parts: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    sq_total = 0.0
    for s in range(0, n, SUBCHUNK):
        xp = _piece64(x[s : s + SUBCHUNK])
        hp = None if hint is None else hint[s : s + SUBCHUNK]
        b, v1, zm, act, wa = _scan_piece(xp, centers, prices, radius, hp)
        best[s : s + b.size], w1[s : s + b.size], zmin[s : s + b.size] = b, v1, zm
        idx_parts.append(s + act)
        vals.append(wa)
        if want_sq:
            sq_total += float(np.einsum("ij,ij->", xp, xp))
    wa = np.concatenate(vals) if vals else np.zeros((0, k))
    idx = np.concatenate(idx_parts) if idx_parts else np.zeros(0, dtype=np.intp)
    is_active = np.zeros(n, dtype=bool)
    is_active[idx] = True
    if hint is None:
        sums, _ = sum_block(x, best, k)
    else:
        ch = np.flatnonzero(best != hint)
        sums = sum_block(x[ch], best[ch], k)[0] - sum_block(x[ch], hint[ch], k)[0]
    return BlockScan(
        best=best,
        w1=w1,
        zmin=zmin,
        interior=_interior(best, w1, zmin, is_active, prices, radius),
        sq_total=sq_total if want_sq else None,
        sums=sums,
        active=_active_rows(x, idx, wa, prices, n_cand, k),
    )


def rescan_block(
    rows: np.ndarray,
    best: np.ndarray,
    w1: np.ndarray,
    zmin: np.ndarray,
    is_active: np.ndarray,
    centers: np.ndarray,
    prices: np.ndarray,
    radius_old: np.ndarray,
    radius_new: np.ndarray,
    n_cand: int,
) -> tuple[np.ndarray, ActiveRows, Interior]:
    """Widen one block's scan from radius_old to radius_new (>=, elementwise) at the same
    prices, computing distances only to the clusters whose radius grew (G).

    best, w1, zmin, is_active: this block's rows from the earlier scan. Returns the new zmin
    (a lower bound: min(old zmin, min_{k in G, k != b} v_ik - R'_k)), the rows that become
    active, with their full candidate lists, and the new interior summary.
    """
    x = rows
    k = centers.shape[0]
    grown = np.flatnonzero(radius_new > radius_old)
    best_i = best.astype(np.intp)
    zmin_new = zmin.copy()
    centers_g, shift_g = centers[grown], prices[grown] + radius_new[grown]
    # Position of each cluster among the grown ones (-1: not grown), so that a row's own best
    # cluster is masked by one scatter instead of a (G, piece) comparison.
    slot = np.full(k, -1, dtype=np.intp)
    slot[grown] = np.arange(grown.size)
    for s in range(0, x.shape[0] if grown.size else 0, SUBCHUNK):
        sl = slice(s, s + SUBCHUNK)
        wg = _values(_piece64(x[sl]), centers_g, shift_g)
        own = slot[best_i[sl]]
        hit = np.flatnonzero(own >= 0)
        wg[own[hit], hit] = np.inf
        np.minimum(zmin_new[sl], wg.min(axis=0), out=zmin_new[sl])
    newly = np.flatnonzero(~is_active & (zmin_new - w1 - radius_new[best_i] <= 0.0))
    wa = np.zeros((0, k))
    if newly.size:
        wa = _values(_piece64(x[newly]), centers, prices).T
    now_active = is_active.copy()
    now_active[newly] = True
    return (
        zmin_new,
        _active_rows(x, newly, wa, prices, n_cand, k),
        _interior(best, w1, zmin_new, now_active, prices, radius_new),
    )


@dataclass(frozen=True)
class BlockState:
    """What one block keeps between the passes of one assignment, where its scan ran (a
    thread's result in this process, or a future on the cluster worker that holds the block):
    best, w1, zmin, is_active (n,) as in ``BlockScan``; actives: the rows each pass made
    active, in pass order (their features stay here: only the few that change cluster are
    ever pulled); interior, sums, sq_total: the last pass's, as in ``BlockScan`` (sums and
    sq_total None after a rescan)."""

    best: np.ndarray
    w1: np.ndarray
    zmin: np.ndarray
    is_active: np.ndarray
    actives: tuple
    interior: Interior
    sums: np.ndarray | None
    sq_total: float | None


@dataclass(frozen=True)
class BlockSummary:
    """What the driver needs of a block after a pass: the rows this pass made active (idx
    local, cand, vals, floor as in ``ActiveRows``, best: their best cluster; no features), and
    the pass's interior, sums and sq_total (see ``BlockState``)."""

    idx: np.ndarray
    cand: np.ndarray
    vals: np.ndarray
    floor: np.ndarray
    best: np.ndarray
    interior: Interior
    sums: np.ndarray | None
    sq_total: float | None


def scan_state(rows: np.ndarray, offset: int, hint: np.ndarray | None, *args: Any) -> BlockState:
    """``scan_block`` (same arguments after ``hint``) kept as a ``BlockState``."""
    scan = scan_block(rows, offset, hint, *args)
    is_active = np.zeros(rows.shape[0], dtype=bool)
    is_active[scan.active.idx] = True
    return BlockState(scan.best, scan.w1, scan.zmin, is_active, (scan.active,), scan.interior, scan.sums, scan.sq_total)


def rescan_state(
    rows: np.ndarray,
    state: BlockState,
    centers: np.ndarray,
    prices: np.ndarray,
    radius_old: np.ndarray,
    radius_new: np.ndarray,
    n_cand: int,
) -> BlockState:
    """``rescan_block`` of a kept scan: the state at the wider radius."""
    zmin, newly, interior = rescan_block(
        rows, state.best, state.w1, state.zmin, state.is_active, centers, prices, radius_old, radius_new, n_cand
    )
    is_active = state.is_active.copy()
    is_active[newly.idx] = True
    return BlockState(state.best, state.w1, zmin, is_active, (*state.actives, newly), interior, None, None)


def summarize(state: BlockState) -> BlockSummary:
    """The driver's part of a block's state after its last pass."""
    a = state.actives[-1]
    return BlockSummary(a.idx, a.cand, a.vals, a.floor, state.best[a.idx], state.interior, state.sums, state.sq_total)


def block_labels(state: BlockState, idx: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Labels of a block's rows: best, with the active rows ``idx`` (local) at ``chosen``."""
    labels = state.best.copy()
    labels[idx] = chosen
    return labels


def active_features(state: BlockState, wanted: Sequence[tuple[int, np.ndarray]]) -> list[np.ndarray]:
    """Features of active rows: for each (pass, positions among that pass's active rows)."""
    return [state.actives[p].x[pos] for p, pos in wanted]


def identity(value: Any) -> Any:
    """The value itself (pulls a kept result back as it is)."""
    return value


def sum_block(rows: np.ndarray, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums (K, n_cols) of all columns, and counts (K,), for ``labels``."""
    x = np.ascontiguousarray(rows, dtype=np.float64)
    n = x.shape[0]
    onehot = sp.csr_matrix((np.ones(n), (labels.astype(np.intp), np.arange(n))), shape=(k, n))
    return np.asarray(onehot @ x), np.bincount(labels, minlength=k).astype(np.int64)


class NumpyBlocks:
    """In-memory rows (n, n_cols) split into blocks of ``chunk_size`` rows, run on a thread pool."""

    def __init__(self, rows: np.ndarray, chunk_size: int = DEFAULT_CHUNK_SIZE, n_threads: int | None = None):
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.rows = rows
        self.n_rows = rows.shape[0]
        self.offsets = np.append(np.arange(0, self.n_rows, chunk_size), self.n_rows)
        self.n_threads = n_threads or min(os.cpu_count() or 1, 8)

    def map(self, fn: Callable[..., Any], *args: Any, per_block: Sequence[tuple] | None = None) -> list:
        """[fn(block_i, *per_block[i], *args) for every block], in block order."""

        return self.keep(fn, *args, per_block=per_block)

    def keep(
        self, fn: Callable[..., Any], *args: Any, per_block: Sequence[tuple] | None = None, with_rows: bool = True
    ) -> list:
        """``map``, its results kept where they were computed (here: the results themselves);
        with_rows False: fn(*per_block[i], *args), without the block's rows."""

        def run(i: int) -> Any:
            extra = per_block[i] if per_block is not None else ()
            if not with_rows:
                return fn(*extra, *args)
            return fn(self.rows[self.offsets[i] : self.offsets[i + 1]], *extra, *args)

        n_blocks = len(self.offsets) - 1
        # numpy and BLAS release the GIL, so threads over blocks use every core. BLAS gets one
        # thread per block (its own threads spin on these small GEMMs and oversubscribe the
        # cores). Results are collected in block order: the schedule cannot change them.
        with one_blas_thread():
            if self.n_threads == 1 or n_blocks == 1:
                return [run(i) for i in range(n_blocks)]
            with ThreadPoolExecutor(self.n_threads) as pool:
                return list(pool.map(run, range(n_blocks)))

    def pull(
        self, fn: Callable[..., Any], kept: Sequence[Any], *args: Any, per_block: Sequence[tuple] | None = None
    ) -> list:
        """[fn(kept_i, *per_block[i], *args)] in block order, for small fns of kept results."""
        return [fn(h, *(per_block[i] if per_block is not None else ()), *args) for i, h in enumerate(kept)]


class DaskBlocks:
    """Rows of a 2-D dask array; each row chunk is one task of ``dask.compute``."""

    def __init__(self, rows: Any, scheduler: Any = None):
        if rows.ndim != 2:
            raise ValueError(f"DaskBlocks needs a 2-D array, got shape {rows.shape}")
        self.rows = rows.rechunk({1: -1})
        self.n_rows = int(self.rows.shape[0])
        self.offsets = np.append(0, np.cumsum(self.rows.chunks[0]))
        self.scheduler = scheduler
        self._blocks = self.rows.to_delayed().ravel().tolist()

    def map(self, fn: Callable[..., Any], *args: Any, per_block: Sequence[tuple] | None = None) -> list:
        """Same contract as ``NumpyBlocks.map``; runs as one dask graph."""
        import dask

        tasks = [
            dask.delayed(fn)(b, *(per_block[i] if per_block is not None else ()), *args)
            for i, b in enumerate(self._blocks)
        ]
        # One BLAS thread per task, as in NumpyBlocks: dask supplies the parallelism.
        with one_blas_thread():
            return list(dask.compute(*tasks, scheduler=self.scheduler))

    def keep(
        self, fn: Callable[..., Any], *args: Any, per_block: Sequence[tuple] | None = None, with_rows: bool = True
    ) -> list:
        """Results come back to the client (as ``map``); without rows, computed here."""
        if not with_rows:
            return [fn(*(per_block[i] if per_block is not None else ()), *args) for i in range(len(self._blocks))]
        return self.map(fn, *args, per_block=per_block)

    pull = NumpyBlocks.pull


def _call_one_blas_thread(fn: Callable[..., Any], *args: Any) -> Any:
    """fn(*args) with one BLAS thread, as NumpyBlocks runs its blocks (same bits; the cluster
    supplies the parallelism)."""
    with one_blas_thread():
        return fn(*args)


def take_rows(rows: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """rows[idx] (a copy): block-local rows pulled to the driver."""
    return rows[idx]


class ClusterBlocks:
    """Row blocks held in the memory of a dask.distributed cluster's workers: ``futures[i]``
    is block i's rows (n_i, n_cols). Every pass is one task per block, which the scheduler
    places where the block and its kept state are; only the results a driver needs (summaries,
    a few rows) are gathered, in block order. With the same blocks as ``NumpyBlocks`` (its
    chunk_size rows each but the last) every result equals NumpyBlocks' bitwise."""

    def __init__(self, client: Any, futures: Sequence[Any], block_rows: Sequence[int]):
        if len(futures) != len(block_rows) or not futures:
            raise ValueError("ClusterBlocks needs one row count per block future, and at least one block")
        self.client = client
        self.futures = list(futures)
        self.offsets = np.append(0, np.cumsum(block_rows)).astype(np.int64)
        self.n_rows = int(self.offsets[-1])

    def keep(
        self, fn: Callable[..., Any], *args: Any, per_block: Sequence[tuple] | None = None, with_rows: bool = True
    ) -> list:
        """One task per block, fn(block_i, *per_block[i], *args) (without the block when
        with_rows is False); returns the futures, whose results stay on the workers."""
        submit = self.client.submit
        return [
            submit(
                _call_one_blas_thread,
                fn,
                *((f,) if with_rows else ()),
                *(per_block[i] if per_block is not None else ()),
                *args,
                pure=False,
            )
            for i, f in enumerate(self.futures)
        ]

    def map(self, fn: Callable[..., Any], *args: Any, per_block: Sequence[tuple] | None = None) -> list:
        """Same contract as ``NumpyBlocks.map``: the results, gathered in block order."""
        return self.client.gather(self.keep(fn, *args, per_block=per_block))

    def pull(
        self, fn: Callable[..., Any], kept: Sequence[Any], *args: Any, per_block: Sequence[tuple] | None = None
    ) -> list:
        """[fn(kept_i, *per_block[i], *args)] computed where kept_i is, gathered in block order."""
        futs = [
            self.client.submit(fn, h, *(per_block[i] if per_block is not None else ()), *args, pure=False)
            for i, h in enumerate(kept)
        ]
        return self.client.gather(futs)

    def take(self, idx: np.ndarray) -> np.ndarray:
        """Rows at sorted global indices ``idx``, pulled from their blocks, in idx order."""
        cuts = np.searchsorted(idx, self.offsets)
        per = [(idx[cuts[b] : cuts[b + 1]] - self.offsets[b],) for b in range(len(self.futures))]
        return np.concatenate(self.pull(take_rows, self.futures, per_block=per))

    def derive(self, fn: Callable[..., Any], *args: Any) -> "ClusterBlocks":
        """Blocks fn(block_i, *args) (same rows per block), computed and kept on the workers."""
        return ClusterBlocks(self.client, self.keep(fn, *args), np.diff(self.offsets).tolist())


def select_columns(rows: np.ndarray, cols: np.ndarray | None, dtype: np.dtype) -> np.ndarray:
    """rows[:, cols] (all columns for None) as a C-contiguous array of ``dtype``."""
    return np.ascontiguousarray(rows if cols is None else rows[:, cols], dtype=dtype)
