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
from functools import cached_property
from typing import Any

import numpy as np

from .blocks import (
    DEFAULT_CHUNK_SIZE,
    BlockSummary,
    Interior,
    NumpyBlocks,
    active_features,
    block_labels,
    identity,
    rescan_state,
    scan_state,
    sum_block,
    summarize,
)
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
    for the same blocks only, label_blocks (per block: its labels, kept where the block is, see
    ``Assignment``) with their per-cluster sums (K, F), and sum ||x||^2."""

    prices: np.ndarray
    radius: np.ndarray | None = None
    label_blocks: list | None = None
    sums: np.ndarray | None = None
    sq_total: float | None = None


@dataclass(frozen=True)
class Assignment:
    """labels (N,) cluster per row (pulled from label_blocks, the per-block labels kept where
    each block was scanned, on first use); prices (K,) dual prices (row i takes argmin_j
    c_ij - p_j up to ties; p_j > 0 only at size_min, < 0 only at size_max); cost = sum_i
    c_i,l(i) (normalised units squared); sizes (K,); sums (K, F): per-cluster sums of the rows
    (for the mean update); scans / widenings: full and partial passes used; active: rows in
    the last sparse solve; gap: final duality gap; next_radius (K,): radius suggested for a
    warm-started next call."""

    label_blocks: list
    blocks: Any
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

    @cached_property
    def labels(self) -> np.ndarray:
        """(N,) labels of every row, in row order."""
        return np.concatenate(self.blocks.pull(identity, self.label_blocks))

    def warm(self) -> WarmStart:
        """Warm start for the next assignment of the same rows."""
        return WarmStart(self.prices, self.next_radius, self.label_blocks, self.sums, self.sq_total)


@dataclass(frozen=True)
class _Active:
    """Active rows of all passes, pass by pass and in block order within a pass: idx global row
    indices, cand, vals, floor as in ``blocks.ActiveRows``, best their best cluster; parts
    (pass, block, count) says where each run of them came from (their features stay with the
    blocks, since only the few that end in another cluster than their best are ever read)."""

    idx: np.ndarray
    cand: np.ndarray
    vals: np.ndarray
    floor: np.ndarray
    best: np.ndarray
    parts: list


@dataclass(frozen=True)
class _Scan:
    """One assignment's scan so far: per-block states (kept where each block is), the active
    rows of every pass, the last pass's merged interior, sums and sq_total."""

    states: list
    active: _Active
    interior: Interior
    sums: np.ndarray
    sq_total: float


def _concat_active(summaries: list[BlockSummary], offsets: np.ndarray, pass_no: int, prev: _Active | None) -> _Active:
    """``prev`` followed by the rows one pass made active in every block (in block order)."""
    parts = [] if prev is None else [prev]
    fields = {
        name: [getattr(p, name) for p in parts] + [getattr(b, name) for b in summaries]
        for name in ("cand", "vals", "floor", "best")
    }
    idx = ([prev.idx] if prev else []) + [int(o) + b.idx for b, o in zip(summaries, offsets)]
    where = (prev.parts if prev else []) + [(pass_no, i, b.idx.size) for i, b in enumerate(summaries)]
    return _Active(idx=np.concatenate(idx), parts=where, **{k: np.concatenate(v) for k, v in fields.items()})


def _merge_interior(parts: list[Interior]) -> Interior:
    excess = parts[0].excess.copy()
    for q in parts[1:]:
        np.minimum(excess, q.excess, out=excess)
    counts = sum((q.counts for q in parts), np.zeros_like(parts[0].counts))
    return Interior(counts=counts, cost=float(sum(q.cost for q in parts)), excess=excess)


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
    hint = None if warm is None else warm.label_blocks
    known_sq = None if warm is None else warm.sq_total
    per = [(o[i], None if hint is None else hint[i]) for i in range(len(o) - 1)]
    states = blocks.keep(scan_state, centers, p0, radius, n_cand, validate, known_sq is None, per_block=per)
    scans = blocks.pull(summarize, states)
    if hint is None:
        sums = np.zeros_like(scans[0].sums)
    else:  # label_blocks come with their sums (Assignment.warm)
        assert warm is not None and warm.sums is not None
        sums = warm.sums.copy()
    for s in scans:
        sums += s.sums
    return _Scan(
        states=states,
        active=_concat_active(scans, blocks.offsets, 0, None),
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
    pass_no: int,
) -> _Scan:
    """Partial rescan: the same scan at a wider radius (see ``blocks.rescan_block``)."""
    per = [(st,) for st in scan.states]
    states = blocks.keep(rescan_state, centers, p0, radius_old, radius_new, n_cand, per_block=per)
    res = blocks.pull(summarize, states)
    return _Scan(
        states=states,
        active=_concat_active(res, blocks.offsets, pass_no, scan.active),
        interior=_merge_interior([r.interior for r in res]),
        sums=scan.sums,
        sq_total=scan.sq_total,
    )


def _problem(
    scan: _Scan, n: int, p0: np.ndarray, start: np.ndarray, radius: np.ndarray | None, lo: int, hi: int
) -> SparseProblem:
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
            prob = _problem(scan, blocks.n_rows, p0, start, radius, lo, hi)
            sol = solve_sparse(prob)
            if sol.certified or sol.failure != "radius" or widening == MAX_WIDENINGS:
                break
            assert radius is not None  # "radius" failures need a scan radius (sparse._certify)
            wider = _wider(sol, prob)
            scan = _widen(blocks, scan, centers, p0, radius, wider, n_cand, widening + 1)
            radius, start = wider, sol.prices
            widenings += 1
        if sol.certified:
            break
        if attempt == MAX_SCANS - 1:
            raise RuntimeError("constrained assignment failed on the full problem")
        p0, radius, n_cand = _rescan_setup(sol, prob, radius, n_cand, k)
    if exact_prices:
        sol = polish_prices(sol, prob)
    return _finish(blocks, sol, prob, scan, attempt + 1, widenings, p_start)


def _wider(sol: SparseSolution, prob: SparseProblem) -> np.ndarray:
    """Radius after a solve that needed to move prices past it: stuck clusters and clusters
    that moved past their radius get ESCALATE times more room."""
    radius = prob.radius
    assert radius is not None  # only solves with a scan radius fail on it
    move = np.abs(sol.prices - prob.p0)
    grow = move > radius
    grow[sol.stuck] = True
    return np.where(grow, np.maximum(ESCALATE * radius, RADIUS_GROWTH * move), radius)


def _rescan_setup(
    sol: SparseSolution, prob: SparseProblem, radius: np.ndarray | None, n_cand: int, k: int
) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Prices, radius and candidate count for a full rescan after an uncertified solve."""
    if sol.failure == "candidates":  # the candidate arcs could not meet the bounds
        n_cand = min(2 * n_cand, k)
    if radius is not None:
        radius = _wider(sol, prob)
    return sol.prices, radius, n_cand


def _moved_rows(blocks: Any, scan: _Scan, moved: np.ndarray, n_cols: int) -> np.ndarray:
    """Features of the active rows at sorted positions ``moved`` of ``scan.active``'s order,
    pulled from the blocks that keep them (only these rows travel)."""
    counts = [c for _, _, c in scan.active.parts]
    starts = np.cumsum([0] + counts)
    part = np.searchsorted(starts, moved, side="right") - 1
    wanted: list[list] = [[] for _ in scan.states]
    order = []  # (part index, block, position in that block's reply), in part order
    for q in np.unique(part):
        pass_no, block, _ = scan.active.parts[q]
        order.append((block, len(wanted[block])))
        wanted[block].append((pass_no, moved[part == q] - starts[q]))
    if not order:
        return np.zeros((0, n_cols))
    got = blocks.pull(active_features, scan.states, per_block=[(w,) for w in wanted])
    return np.concatenate([got[b][j] for b, j in order])


def _finish(
    blocks: Any,
    sol: SparseSolution,
    prob: SparseProblem,
    scan: _Scan,
    scans: int,
    widenings: int,
    p_start: np.ndarray,
) -> Assignment:
    k = prob.p0.shape[0]
    act = scan.active
    pick = np.arange(act.idx.size), sol.slot
    chosen = prob.cand[pick]
    # Each block's labels are its best clusters with its active rows at their chosen ones.
    offs = blocks.offsets
    owner = np.searchsorted(offs, act.idx, side="right") - 1
    by_block = np.argsort(owner, kind="stable")
    cuts = np.searchsorted(owner[by_block], np.arange(len(offs)))
    per = [
        (act.idx[by_block[cuts[b] : cuts[b + 1]]] - offs[b], chosen[by_block[cuts[b] : cuts[b + 1]]])
        for b in range(len(offs) - 1)
    ]
    label_blocks = blocks.keep(block_labels, per_block=[(st, *p) for st, p in zip(scan.states, per)], with_rows=False)
    cost = scan.sq_total + scan.interior.cost + float(prob.cost[pick].sum())
    sizes = scan.interior.counts + np.bincount(chosen, minlength=k).astype(np.int64)
    # Sums by best cluster, corrected for the active rows that ended elsewhere.
    moved = np.flatnonzero(chosen != act.best)
    x_moved = _moved_rows(blocks, scan, moved, scan.sums.shape[1])
    sums = scan.sums + sum_block(x_moved, chosen[moved], k)[0] - sum_block(x_moved, act.best[moved], k)[0]
    n = blocks.n_rows
    move = np.abs(sol.prices - p_start)
    per_row = abs(cost) / max(n, 1)
    floor = max(RADIUS_FLOOR_REL * per_row, RADIUS_SHARE * float(move.max()))
    # Capped: a one-off jump (e.g. from a sample's prices to the full data's) must not make
    # every later scan wide; a cluster that needs more room gets it by widening.
    radius = np.minimum(np.maximum(RADIUS_GROWTH * move, floor), RADIUS_CAP_REL * per_row)
    return Assignment(
        label_blocks=label_blocks,
        blocks=blocks,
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
