"""Row blocks of a data set and the two per-block passes the constrained K-means needs.

A data set is seen as consecutive row blocks of a 2-D float array (n_rows, n_raw): a trajectory
array (N, T, 3) is viewed as (N, 3T). ``NumpyBlocks`` slices an in-memory array into blocks of
``chunk_size`` rows; ``DaskBlocks`` uses the row chunks of a dask array and runs every block as one
dask task (threads locally, or the active dask.distributed client). Both hand the same block
functions the same rows, and the driver merges block results in block order, so numpy and dask
give bitwise-identical results when the dask row chunks equal ``chunk_size``.

Block functions:
- ``scan_block``: squared distances to the centres minus prices, per-row best cluster, and the
  "active" rows (those a price move within the given per-cluster radius could reassign) with
  their ``n_cand`` cheapest clusters; the rest is summarised per cluster (count, cost, slack).
- ``sum_block``: per-cluster sums of all raw columns and counts for given labels.
Memory per block is O(chunk_size x K); nothing N x K is ever built.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import scipy.sparse as sp

DEFAULT_CHUNK_SIZE = 16_384


def label_dtype(k: int) -> np.dtype:
    """Smallest signed integer dtype that holds cluster ids 0..k-1."""
    return np.dtype(np.int16) if k <= np.iinfo(np.int16).max else np.dtype(np.int32)


@dataclass(frozen=True)
class BlockScan:
    """Result of ``scan_block`` for one block of n rows against K centres, prices p0, radius R.

    Values v_ij = c_ij - p0_j with c_ij = ||x_i - mu_j||^2 (feature space, normalised units);
    b(i) = argmin_j v_ij (lowest index on ties). A row is "interior" when
        z_i = min_{k != b} (v_ik - R_k) - (v_ib + R_b) > 0,
    i.e. no price move with |delta_j| <= R_j can make another cluster as cheap; all others are
    "active".
    best: (n,) b(i) for every row.
    interior_counts (K,), interior_cost (sum of c_i,b), interior_excess (K,): per best cluster,
      the count, and the smallest z_i (inf when none), over interior rows.
    active: (n_a,) block-local row indices; cand (n_a, m) their m cheapest clusters (unordered),
      cand_cost (n_a, m) the true costs c_ij of those, floor (n_a,) a lower bound on v_ik for
      every cluster k not in cand (inf when m == K).
    """

    best: np.ndarray
    interior_counts: np.ndarray
    interior_cost: float
    interior_excess: np.ndarray
    active: np.ndarray
    cand: np.ndarray
    cand_cost: np.ndarray
    floor: np.ndarray


def features(rows: np.ndarray, cols: np.ndarray | None) -> np.ndarray:
    """Float64 feature rows: the selected raw columns (all when ``cols`` is None)."""
    x = np.asarray(rows, dtype=np.float64)
    return x if cols is None else x[:, cols]


def check_finite(rows: np.ndarray, offset: int = 0) -> None:
    """Raise ValueError naming the first row that holds NaN or inf."""
    bad = ~np.isfinite(rows).all(axis=1)
    if bad.any():
        raise ValueError(f"input holds NaN or inf (first at row {offset + int(np.argmax(bad))})")


def _first_argmin(w: np.ndarray, wmin: np.ndarray) -> np.ndarray:
    """Lowest row index k with w[k, i] == wmin[i], per column i of a (K, n) array."""
    out = np.empty(w.shape[1], dtype=np.intp)
    # argmin along axis 0 of a (K, n) array is strided and slow in numpy; K row compares
    # (last to first, so the lowest index wins) are contiguous and about twice as fast.
    for k in range(w.shape[0] - 1, -1, -1):
        out[w[k] == wmin] = k
    return out


def scan_block(rows: np.ndarray, offset: int, cols: np.ndarray | None, centers: np.ndarray,
               prices: np.ndarray, radius: np.ndarray | None, n_cand: int,
               validate: bool) -> BlockScan:
    """Scan one block (global first row ``offset``) against ``centers`` (K, F), prices (K,).

    radius (K,) or None (every row active); ``validate`` checks the rows for NaN/inf first.
    See ``BlockScan`` for the outputs.
    """
    if validate:
        check_finite(rows, offset)
    x = features(rows, cols)
    n, k = x.shape[0], centers.shape[0]
    xx = np.einsum("ij,ij->i", x, x)
    # w[j, i] = c_ij - p_j - ||x_i||^2, cluster-major so that reductions over clusters are
    # contiguous; the per-row constant drops out of every comparison and scaling by -2 is exact.
    w = (-2.0 * centers) @ x.T
    w += (np.einsum("ij,ij->i", centers, centers) - prices)[:, None]
    cols_n = np.arange(n)
    w1 = w.min(axis=0)
    best = _first_argmin(w, w1)
    if radius is None:
        is_active = np.ones(n, dtype=bool)
        z = np.zeros(n)
    elif k == 1:
        is_active = np.zeros(n, dtype=bool)
        z = np.full(n, np.inf)
    else:
        shifted = w - radius[:, None]
        shifted[best, cols_n] = np.inf
        z = shifted.min(axis=0) - w1 - radius[best]
        is_active = z <= 0.0

    inner = ~is_active
    ib = best[inner]
    interior_counts = np.bincount(ib, minlength=k).astype(np.int64)
    interior_excess = np.full(k, np.inf)
    np.minimum.at(interior_excess, ib, z[inner])
    interior_cost = float((w1[inner] + xx[inner] + prices[ib]).sum())

    active = np.flatnonzero(is_active)
    wa = w[:, active].T
    ra = np.arange(active.size)[:, None]
    m = min(n_cand, k)
    if m < k:
        part = np.argpartition(wa, m, axis=1)
        cand = part[:, :m]
        floor = wa[ra[:, 0], part[:, m]] + xx[active]
    else:
        cand = np.broadcast_to(np.arange(k), (active.size, k)).copy()
        floor = np.full(active.size, np.inf)
    cand_cost = wa[ra, cand] + xx[active, None] + prices[cand]
    dt = label_dtype(k)
    return BlockScan(best=best.astype(dt), interior_counts=interior_counts,
                     interior_cost=interior_cost, interior_excess=interior_excess,
                     active=active, cand=cand.astype(dt), cand_cost=cand_cost, floor=floor)


def sum_block(rows: np.ndarray, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums (K, n_raw) of all raw columns, and counts (K,), for ``labels``."""
    x = np.asarray(rows, dtype=np.float64)
    n = x.shape[0]
    onehot = sp.csr_matrix((np.ones(n), (labels.astype(np.intp), np.arange(n))), shape=(k, n))
    return np.asarray(onehot @ x), np.bincount(labels, minlength=k).astype(np.int64)


class NumpyBlocks:
    """In-memory rows (n, n_raw) split into blocks of ``chunk_size`` rows, run on a thread pool."""

    def __init__(self, rows: np.ndarray, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 n_threads: int | None = None):
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.rows = rows
        self.n_rows = rows.shape[0]
        self.offsets = np.append(np.arange(0, self.n_rows, chunk_size), self.n_rows)
        self.n_threads = n_threads or min(os.cpu_count() or 1, 8)

    def map(self, fn: Callable[..., Any], *args: Any,
            per_block: Sequence[tuple] | None = None) -> list:
        """[fn(block_i, *per_block[i], *args) for every block], in block order."""
        def run(i: int) -> Any:
            extra = per_block[i] if per_block is not None else ()
            return fn(self.rows[self.offsets[i]:self.offsets[i + 1]], *extra, *args)

        n_blocks = len(self.offsets) - 1
        if self.n_threads == 1 or n_blocks == 1:
            return [run(i) for i in range(n_blocks)]
        # numpy and BLAS release the GIL, so threads over blocks use every core; results are
        # collected in block order, so the thread schedule cannot change them.
        with ThreadPoolExecutor(self.n_threads) as pool:
            return list(pool.map(run, range(n_blocks)))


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

    def map(self, fn: Callable[..., Any], *args: Any,
            per_block: Sequence[tuple] | None = None) -> list:
        """Same contract as ``NumpyBlocks.map``; runs as one dask graph."""
        import dask

        tasks = [dask.delayed(fn)(b, *(per_block[i] if per_block is not None else ()), *args)
                 for i, b in enumerate(self._blocks)]
        return list(dask.compute(*tasks, scheduler=self.scheduler))
