"""Exact size-constrained assignment of every row to fixed centres, block by block.

``assign_blocks`` is the driver: one scan over the blocks (``blocks.scan_block``: O(N K F) GEMM in
chunks) yields the best cluster of every row plus the "active" rows that a price move within a
per-cluster radius R could reassign; the sparse solver (``sparse.solve_sparse``) solves the
constrained problem on those exactly and certifies the result for all rows. Without a
certificate it rescans with the new prices and a wider radius; with all rows active and all
clusters as candidates the problem is the full one, so the loop always ends with the exact
optimum of
    min sum_i ||x_i - mu_l(i)||^2  s.t.  size_min <= |cluster j| <= size_max
(the min-cost-flow optimum, up to float rounding). Warm prices and radii (from the previous
Lloyd iteration or a fit on a sample) make one scan with few active rows the common case.

``constrained_assign`` is the public entry for in-memory feature rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .blocks import DEFAULT_CHUNK_SIZE, NumpyBlocks, label_dtype, scan_block, sum_block
from .sparse import SparseProblem, SparseSolution, solve_sparse
from .validate import check_features, resolve_sizes

DEFAULT_N_CAND = 6       # candidate clusters kept per active row
MAX_PASSES = 6           # scans before the last one takes all rows x all clusters
RADIUS_GROWTH = 2.0      # next radius = growth x this call's price move (per cluster)
RADIUS_FLOOR_REL = 1e-2  # smallest radius, relative to the mean cost per row
RADIUS_SHARE = 0.5       # smallest radius, relative to this call's largest price move
ESCALATE = 8.0           # radius growth after an uncertified scan


@dataclass(frozen=True)
class Assignment:
    """labels (N,) cluster per row; prices (K,) dual prices (row i takes argmin_j c_ij - p_j up to
    ties; p_j > 0 only at size_min, < 0 only at size_max); cost = sum_i c_i,l(i) (normalised units
    squared); sizes (K,); sums (K, F): per-cluster sums of the rows (for the mean update);
    passes: scans used; active: rows in the last sparse solve; gap: final duality gap;
    next_radius (K,): radius suggested for a warm-started next call."""

    labels: np.ndarray
    prices: np.ndarray
    cost: float
    sizes: np.ndarray
    sums: np.ndarray
    passes: int
    active: int
    gap: float
    next_radius: np.ndarray


@dataclass(frozen=True)
class _Merged:
    """Block scans concatenated in block order (see ``blocks.BlockScan``)."""

    prob: SparseProblem
    best: np.ndarray
    rows: np.ndarray
    active_x: np.ndarray
    fixed_sums: np.ndarray
    cost: float


def _merge(scans: list, offsets: np.ndarray, p0: np.ndarray, radius: np.ndarray | None,
           lo: int, hi: int) -> _Merged:
    k = p0.shape[0]
    counts = np.zeros(k, dtype=np.int64)
    excess = np.full(k, np.inf)
    sums = np.zeros_like(scans[0].interior_sums)
    cost = 0.0
    for s in scans:
        counts += s.interior_counts
        np.minimum(excess, s.interior_excess, out=excess)
        sums += s.interior_sums
        cost += s.interior_cost + s.sq_total
    prob = SparseProblem(
        cand=np.concatenate([s.cand for s in scans]),
        cost=np.concatenate([s.cand_cost for s in scans]),
        floor=np.concatenate([s.floor for s in scans]),
        fixed_counts=counts, fixed_excess=excess, radius=radius, p0=p0, lo=lo, hi=hi)
    return _Merged(prob=prob, best=np.concatenate([s.best for s in scans]),
                   rows=np.concatenate([off + s.active for s, off in zip(scans, offsets[:-1])]),
                   active_x=np.concatenate([s.active_x for s in scans]), fixed_sums=sums,
                   cost=cost)


def assign_blocks(blocks: Any, centers: np.ndarray, lo: int, hi: int,
                  prices: np.ndarray | None = None, radius: np.ndarray | None = None,
                  n_cand: int = DEFAULT_N_CAND, validate: bool = False) -> Assignment:
    """Exact constrained assignment of all feature rows of ``blocks`` (NumpyBlocks/DaskBlocks).

    centers (K, F); lo, hi size bounds (already checked
    feasible). prices (K,) warm start (None: zeros); radius (K,) how far each price may move
    before a rescan is needed (None: every row is active on the first scan).
    """
    k = centers.shape[0]
    centers = np.ascontiguousarray(centers, dtype=np.float64)
    p0 = np.zeros(k) if prices is None else np.asarray(prices, dtype=np.float64).copy()
    p_start = p0
    radius = None if radius is None else np.asarray(radius, dtype=np.float64).copy()
    n_cand = max(2, min(n_cand, k))
    per_block = [(int(o),) for o in blocks.offsets[:-1]]
    for attempt in range(MAX_PASSES):
        last = attempt == MAX_PASSES - 1
        if last:   # the full problem: the certificate holds by construction
            radius, n_cand = None, k
        scans = blocks.map(scan_block, centers, p0, radius, n_cand,
                           validate and attempt == 0, per_block=per_block)
        merged = _merge(scans, blocks.offsets, p0, radius, lo, hi)
        prob = merged.prob
        sol = solve_sparse(prob)
        if sol.certified:
            break
        if last:
            raise RuntimeError("constrained assignment failed on the full problem")
        p0, radius, n_cand = _escalate(sol, prob, radius, n_cand, k, attempt)
    return _finish(sol, merged, attempt + 1, p_start)


def _escalate(sol: SparseSolution, prob: SparseProblem, radius: np.ndarray | None, n_cand: int,
              k: int, attempt: int) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Prices, radius and candidate count for the next scan after an uncertified solve:
    clusters that were stuck or moved past their radius get a wider one."""
    if not sol.feasible and sol.stuck.size == 0:   # the candidate arcs cannot meet the bounds
        n_cand = min(2 * n_cand, k)
    if radius is None or attempt >= MAX_PASSES - 3:
        return sol.prices, None, n_cand
    move = np.abs(sol.prices - prob.p0)
    grow = move > radius
    grow[sol.stuck] = True
    radius = np.where(grow, np.maximum(ESCALATE * radius, RADIUS_GROWTH * move), radius)
    return sol.prices, radius, n_cand


def _finish(sol: SparseSolution, merged: _Merged, passes: int, p_start: np.ndarray) -> Assignment:
    prob, rows = merged.prob, merged.rows
    k = prob.p0.shape[0]
    n = merged.best.shape[0]
    labels = merged.best.astype(label_dtype(k))
    pick = np.arange(rows.size), sol.slot
    chosen = prob.cand[pick]
    labels[rows] = chosen
    cost = merged.cost + float(prob.cost[pick].sum())
    sizes = np.bincount(labels, minlength=k).astype(np.int64)
    active_sums, _ = sum_block(merged.active_x, chosen, k)
    move = np.abs(sol.prices - p_start)
    floor = max(RADIUS_FLOOR_REL * max(cost, 0.0) / max(n, 1), RADIUS_SHARE * float(move.max()))
    next_radius = np.maximum(RADIUS_GROWTH * move, floor)
    return Assignment(labels=labels, prices=sol.prices, cost=cost, sizes=sizes,
                      sums=merged.fixed_sums + active_sums, passes=passes,
                      active=int(rows.size), gap=sol.gap, next_radius=next_radius)


def constrained_assign(X: np.ndarray, centers: np.ndarray, size_min: int | None = None,
                       size_max: int | None = None, *, prices: np.ndarray | None = None,
                       chunk_size: int = DEFAULT_CHUNK_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Exact min/max-size assignment of feature rows X (N, F) to centres (K, F).

    Minimises sum_i ||x_i - mu_l(i)||^2 subject to size_min <= cluster size <= size_max (defaults:
    0 and N). Returns (labels (N,) int, prices (K,) float64); ``prices`` warm-starts from an
    earlier solution. Raises ValueError on NaN/inf, shape mismatch or infeasible sizes.
    """
    X = check_features(X)
    centers = np.asarray(centers, dtype=np.float64)
    if centers.ndim != 2 or centers.shape[1] != X.shape[1]:
        raise ValueError(f"centers must be (K, {X.shape[1]}), got {centers.shape}")
    check_features(centers)
    lo, hi = resolve_sizes(X.shape[0], centers.shape[0], size_min if size_min is not None else 0,
                           size_max)
    res = assign_blocks(NumpyBlocks(X, chunk_size), centers, lo, hi, prices=prices)
    return res.labels, res.prices
