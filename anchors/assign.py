"""Exact size-constrained assignment of every row to fixed centres, block by block.

``assign_blocks`` is the driver: one scan over the blocks (``blocks.scan_block``: O(N K F) GEMM in
chunks) yields the best cluster of every row plus the "active" rows that a price move within a
per-cluster radius R could reassign; the sparse solver (``sparse.solve_sparse``) solves the
constrained problem on those exactly and certifies the result for all rows. When a cluster's
price has to move past its radius, a partial rescan (distances to the grown clusters only)
widens the active set; other certificate failures rescan fully around the new prices. With all
rows active and all clusters as candidates the problem is the full one, so the loop always ends
with the exact optimum of
    min sum_i ||x_i - mu_l(i)||^2  s.t.  size_min <= |cluster j| <= size_max
(the min-cost-flow optimum, up to float rounding). Warm prices and radii (from the previous
Lloyd iteration or a fit on a sample) make one scan with few active rows the common case.

``constrained_assign`` is the public entry for in-memory feature rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .blocks import DEFAULT_CHUNK_SIZE, Interior, NumpyBlocks, rescan_block, scan_block, sum_block
from .sparse import SparseProblem, SparseSolution, polish_prices, solve_sparse
from .validate import check_features, resolve_sizes

DEFAULT_N_CAND = 6  # candidate clusters kept per active row
MAX_SCANS = 4  # full scans before the last one takes all rows x all clusters
MAX_WIDENINGS = 3  # partial rescans per full scan
# Radius suggested for the next call (per cluster): a narrow scan has few active rows and a
# cluster that needs more room gets it by a cheap widening, so these err on the small side.
RADIUS_GROWTH = 2.0  # growth x this call's price move ...
RADIUS_SHARE = 0.25  # ... and at least this share of the largest move
RADIUS_FLOOR_REL = 3e-3  # ... and at least this, relative to the mean cost per row,
RADIUS_CAP_REL = 0.05  # ... and at most this
ESCALATE = 4.0  # radius growth of a cluster that had to move past its radius


@dataclass(frozen=True)
class WarmStart:
    """What an earlier assignment tells the next one: prices (K,); radius (K,) or None (how
    far each price may move before a rescan, None: every row active on the first scan); and,
    for the same rows only, labels (N,) with their per-cluster sums (K, F), and sum ||x||^2."""

    prices: np.ndarray
    radius: np.ndarray | None = None
    labels: np.ndarray | None = None
    sums: np.ndarray | None = None
    sq_total: float | None = None


@dataclass(frozen=True)
class Assignment:
    """labels (N,) cluster per row; prices (K,) dual prices (row i takes argmin_j c_ij - p_j up to
    ties; p_j > 0 only at size_min, < 0 only at size_max); cost = sum_i c_i,l(i) (normalised units
    squared); sizes (K,); sums (K, F): per-cluster sums of the rows (for the mean update);
    scans / widenings: full and partial passes used; active: rows in the last sparse solve;
    gap: final duality gap; next_radius (K,): radius suggested for a warm-started next call."""

    labels: np.ndarray
    prices: np.ndarray
    cost: float
    sizes: np.ndarray
    sums: np.ndarray
    sq_total: float
    scans: int
    widenings: int
    active: int
    gap: float
    next_radius: np.ndarray

    def warm(self) -> WarmStart:
        """Warm start for the next assignment of the same rows."""
        return WarmStart(self.prices, self.next_radius, self.labels, self.sums, self.sq_total)


@dataclass(frozen=True)
class _Active:
    """Active rows of all blocks in block order: idx global row indices, cand, vals, floor as
    in ``blocks.ActiveRows``; their rows stay in per-block pieces (x_parts, same order), since
    only the few that end in another cluster than their best are ever read."""

    idx: np.ndarray
    cand: np.ndarray
    vals: np.ndarray
    floor: np.ndarray
    x_parts: list

    def rows(self, which: np.ndarray) -> np.ndarray:
        """Feature rows of the active rows at sorted positions ``which`` of this order."""
        starts = np.cumsum([0] + [len(x) for x in self.x_parts])
        part = np.searchsorted(starts, which, side="right") - 1
        pieces = [self.x_parts[p][which[part == p] - starts[p]] for p in np.unique(part)]
        return np.concatenate(pieces) if pieces else np.zeros((0, self.x_parts[0].shape[1]))


@dataclass(frozen=True)
class _Scan:
    """All block scans of one pass, concatenated in block order (see ``blocks.BlockScan``)."""

    best: np.ndarray
    w1: np.ndarray
    zmin: np.ndarray
    is_active: np.ndarray
    active: _Active
    interior: Interior
    sums: np.ndarray
    sq_total: float


def _concat_active(parts: list, offsets: list[int]) -> _Active:
    """ActiveRows (or _Active) pieces, with their global row offsets, as one _Active."""
    return _Active(
        idx=np.concatenate([o + a.idx for a, o in zip(parts, offsets)]),
        cand=np.concatenate([a.cand for a in parts]),
        vals=np.concatenate([a.vals for a in parts]),
        floor=np.concatenate([a.floor for a in parts]),
        x_parts=[x for a in parts for x in (a.x_parts if isinstance(a, _Active) else [a.x])],
    )


def _merge_interior(parts: list[Interior]) -> Interior:
    excess = parts[0].excess.copy()
    for q in parts[1:]:
        np.minimum(excess, q.excess, out=excess)
    return Interior(counts=sum(q.counts for q in parts), cost=float(sum(q.cost for q in parts)), excess=excess)


def _full_scan(
    blocks: Any,
    centers: np.ndarray,
    p0: np.ndarray,
    radius: np.ndarray | None,
    warm: WarmStart | None,
    n_cand: int,
    validate: bool,
) -> _Scan:
    o = [int(v) for v in blocks.offsets]
    hint = None if warm is None else warm.labels
    known_sq = None if warm is None else warm.sq_total
    per = [(o[i], None if hint is None else hint[o[i] : o[i + 1]]) for i in range(len(o) - 1)]
    scans = blocks.map(scan_block, centers, p0, radius, n_cand, validate, known_sq is None, per_block=per)
    active = _concat_active([s.active for s in scans], o[:-1])
    is_active = np.zeros(blocks.n_rows, dtype=bool)
    is_active[active.idx] = True
    sums = np.zeros_like(scans[0].sums) if hint is None else warm.sums.copy()
    for s in scans:
        sums += s.sums
    return _Scan(
        best=np.concatenate([s.best for s in scans]),
        w1=np.concatenate([s.w1 for s in scans]),
        zmin=np.concatenate([s.zmin for s in scans]),
        is_active=is_active,
        active=active,
        interior=_merge_interior([s.interior for s in scans]),
        sums=sums,
        sq_total=known_sq if known_sq is not None else float(sum(s.sq_total for s in scans)),
    )


def _widen(
    blocks: Any,
    scan: _Scan,
    centers: np.ndarray,
    p0: np.ndarray,
    radius_old: np.ndarray,
    radius_new: np.ndarray,
    n_cand: int,
) -> _Scan:
    """Partial rescan: the same scan at a wider radius (see ``blocks.rescan_block``)."""
    o = blocks.offsets
    per = [
        (
            scan.best[o[i] : o[i + 1]],
            scan.w1[o[i] : o[i + 1]],
            scan.zmin[o[i] : o[i + 1]],
            scan.is_active[o[i] : o[i + 1]],
        )
        for i in range(len(o) - 1)
    ]
    res = blocks.map(rescan_block, centers, p0, radius_old, radius_new, n_cand, per_block=per)
    new = _concat_active([r[1] for r in res], [int(v) for v in o[:-1]])
    is_active = scan.is_active.copy()
    is_active[new.idx] = True
    return _Scan(
        best=scan.best,
        w1=scan.w1,
        zmin=np.concatenate([r[0] for r in res]),
        is_active=is_active,
        active=_concat_active([scan.active, new], [0, 0]),
        interior=_merge_interior([r[2] for r in res]),
        sums=scan.sums,
        sq_total=scan.sq_total,
    )


def _problem(
    scan: _Scan, p0: np.ndarray, start: np.ndarray, radius: np.ndarray | None, lo: int, hi: int
) -> SparseProblem:
    n = scan.best.shape[0]
    act = scan.active
    # cost of every row at its best cluster: the scale that sets the price overshoots
    best_cost = (
        scan.interior.cost + float(act.vals.min(axis=1).sum()) + scan.sq_total
        if act.idx.size
        else scan.interior.cost + scan.sq_total
    )
    return SparseProblem(
        cand=act.cand,
        cost=act.vals,
        floor=act.floor,
        fixed_counts=scan.interior.counts,
        fixed_excess=scan.interior.excess,
        radius=radius,
        p0=p0,
        start=start,
        lo=lo,
        hi=hi,
        cost_scale=max(best_cost / max(n, 1), 1e-12),
    )


def assign_blocks(
    blocks: Any,
    centers: np.ndarray,
    lo: int,
    hi: int,
    warm: WarmStart | None = None,
    n_cand: int = DEFAULT_N_CAND,
    validate: bool = False,
    exact_prices: bool = False,
) -> Assignment:
    """Exact constrained assignment of all feature rows of ``blocks`` (NumpyBlocks/DaskBlocks).

    centers (K, F); lo, hi size bounds (already checked feasible); warm: see ``WarmStart``
    (None: zero prices, every row active on the first scan). ``validate`` checks for NaN/inf.
    exact_prices: return prices with a zero duality gap (``sparse.dual_prices``) instead of
    the price adjustment's eps-optimal ones (which are what a warm start needs).
    """
    k = centers.shape[0]
    centers = np.ascontiguousarray(centers, dtype=np.float64)
    p_start = np.zeros(k) if warm is None else np.asarray(warm.prices, dtype=np.float64).copy()
    p0 = p_start
    radius = None if warm is None or warm.radius is None else np.asarray(warm.radius, dtype=np.float64).copy()
    n_cand = max(2, min(n_cand, k))
    widenings = 0
    for attempt in range(MAX_SCANS):
        if attempt == MAX_SCANS - 1:  # the full problem: the certificate holds by construction
            radius, n_cand = None, k
        scan = _full_scan(blocks, centers, p0, radius, warm, n_cand, validate and attempt == 0)
        start = p0
        for widening in range(MAX_WIDENINGS + 1):
            prob = _problem(scan, p0, start, radius, lo, hi)
            sol = solve_sparse(prob)
            if sol.certified or sol.failure != "radius" or widening == MAX_WIDENINGS:
                break
            wider = _wider(sol, prob)
            scan = _widen(blocks, scan, centers, p0, radius, wider, n_cand)
            radius, start = wider, sol.prices
            widenings += 1
        if sol.certified:
            break
        if attempt == MAX_SCANS - 1:
            raise RuntimeError("constrained assignment failed on the full problem")
        p0, radius, n_cand = _rescan_setup(sol, prob, radius, n_cand, k)
    if exact_prices:
        sol = polish_prices(sol, prob)
    return _finish(sol, prob, scan, attempt + 1, widenings, p_start)


def _wider(sol: SparseSolution, prob: SparseProblem) -> np.ndarray:
    """Radius after a solve that needed to move prices past it: stuck clusters and clusters
    that moved past their radius get ESCALATE times more room."""
    move = np.abs(sol.prices - prob.p0)
    grow = move > prob.radius
    grow[sol.stuck] = True
    return np.where(grow, np.maximum(ESCALATE * prob.radius, RADIUS_GROWTH * move), prob.radius)


def _rescan_setup(
    sol: SparseSolution, prob: SparseProblem, radius: np.ndarray | None, n_cand: int, k: int
) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Prices, radius and candidate count for a full rescan after an uncertified solve."""
    if sol.failure == "candidates":  # the candidate arcs could not meet the bounds
        n_cand = min(2 * n_cand, k)
    if radius is not None:
        radius = _wider(sol, prob)
    return sol.prices, radius, n_cand


def _finish(
    sol: SparseSolution, prob: SparseProblem, scan: _Scan, scans: int, widenings: int, p_start: np.ndarray
) -> Assignment:
    k = prob.p0.shape[0]
    act = scan.active
    labels = scan.best.copy()
    pick = np.arange(act.idx.size), sol.slot
    chosen = prob.cand[pick]
    labels[act.idx] = chosen
    cost = scan.sq_total + scan.interior.cost + float(prob.cost[pick].sum())
    sizes = np.bincount(labels, minlength=k).astype(np.int64)
    # Sums by best cluster, corrected for the active rows that ended elsewhere.
    moved = np.flatnonzero(chosen != scan.best[act.idx])
    x_moved = act.rows(moved)
    sums = scan.sums + sum_block(x_moved, chosen[moved], k)[0] - sum_block(x_moved, scan.best[act.idx][moved], k)[0]
    n = labels.shape[0]
    move = np.abs(sol.prices - p_start)
    per_row = abs(cost) / max(n, 1)
    floor = max(RADIUS_FLOOR_REL * per_row, RADIUS_SHARE * float(move.max()))
    # Capped: a one-off jump (e.g. from a sample's prices to the full data's) must not make
    # every later scan wide; a cluster that needs more room gets it by widening.
    radius = np.minimum(np.maximum(RADIUS_GROWTH * move, floor), RADIUS_CAP_REL * per_row)
    return Assignment(
        labels=labels,
        prices=sol.prices,
        cost=cost,
        sizes=sizes,
        sums=sums,
        sq_total=scan.sq_total,
        scans=scans,
        widenings=widenings,
        active=int(act.idx.size),
        gap=sol.gap,
        next_radius=radius,
    )


def constrained_assign(
    X: np.ndarray,
    centers: np.ndarray,
    size_min: int | None = None,
    size_max: int | None = None,
    *,
    prices: np.ndarray | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact min/max-size assignment of feature rows X (N, F) to centres (K, F).

    Minimises sum_i ||x_i - mu_l(i)||^2 subject to size_min <= cluster size <= size_max (defaults:
    0 and N). Returns (labels (N,) int, prices (K,) float64): dual prices with a zero duality
    gap, i.e. each row's label minimises c_ij - p_j (up to ties), p_j > 0 only where cluster j
    has size_min rows and p_j < 0 only where it has size_max. ``prices`` warm-starts from an
    earlier solution. Raises ValueError on NaN/inf, shape mismatch or infeasible sizes.
    """
    X = check_features(X)
    centers = np.asarray(centers, dtype=np.float64)
    if centers.ndim != 2 or centers.shape[1] != X.shape[1]:
        raise ValueError(f"centers must be (K, {X.shape[1]}), got {centers.shape}")
    check_features(centers)
    lo, hi = resolve_sizes(X.shape[0], centers.shape[0], size_min if size_min is not None else 0, size_max)
    warm = None if prices is None else WarmStart(np.asarray(prices, dtype=np.float64))
    res = assign_blocks(NumpyBlocks(X, chunk_size), centers, lo, hi, warm, exact_prices=True)
    return res.labels, res.prices
