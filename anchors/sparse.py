"""Exact size-constrained assignment on a sparse candidate set, with a certificate of optimality.

Problem (the transportation LP behind constrained K-means, integral by total unimodularity):
    minimise sum_i c_{i,l(i)}  subject to  lo <= |{i : l(i) = j}| <= hi  for every cluster j.
Its dual has one price p_j per cluster: each point takes argmin_j (c_ij - p_j); p_j > 0 only where
cluster j is exactly at lo, p_j < 0 only where it is exactly at hi.

Here only the "active" points are free, each among its m candidate clusters; the other points are
fixed to their best cluster and enter as counts. The solver
1. runs price adjustment (coordinate ascent on the dual: per violated cluster, move its price by
   the exact amount that pulls in or pushes out the missing points, plus a small overshoot eps so
   that ties cannot ping-pong), O(entries of that cluster) per step;
2. computes the duality gap  gap = sum_i r_i + sum_j CS_j  (r_i = reduced cost of i's cluster
   over its best; CS_j = p_j (s_j - lo) or -p_j (hi - s_j)). Every optimal solution only uses
   arcs whose reduced cost is <= gap, so all points with a single such arc are fixed and the
   rest (the boundary: ties and near-ties) are solved exactly by min-cost flow;
3. certifies that the fixed points and non-candidate clusters cannot matter: their reduced cost
   under the final prices, bounded from the scan-time margins and price moves, exceeds the gap.
If step 3 fails (or the candidates cannot meet the bounds) the caller rescans with the new prices
and wider margins; with all points active and all clusters candidates the certificate is trivial.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mcf import min_cost_assignment

EPS_START_REL = 1e-2  # first price overshoot (cold start), relative to the cost scale
EPS_WARM = 0.02  # first overshoot of a warm start, relative to the median scan radius
EPS_FACTOR = 0.05  # overshoot shrink per eps-scaling phase
EPS_REL = 1e-5  # last overshoot, relative to the cost scale
TOL_REL = 1e-11  # float slack in reduced-cost comparisons, relative to the largest |cost|
MAX_SWEEPS = 200  # price-adjustment sweeps before the min-cost flow takes over the whole set
FLOOR_DEPTH = 16  # points per cluster examined for the non-candidate bounds of dual_prices


@dataclass(frozen=True)
class SparseProblem:
    """Active points (n, m candidates each) plus fixed interior counts; see module docstring.

    cand (n, m) cluster ids, cost (n, m) float64 true costs c_ij, floor (n,) lower bound on
    c_ik - p0_k for clusters k outside cand; fixed_counts (K,) interior points per cluster,
    fixed_excess (K,) their smallest scan slack z (see ``blocks.BlockScan``), radius (K,) the
    scan radius R (None: no interior points); p0 (K,) scan prices; start (K,) prices to start
    the ascent from (a warm start within the radius); bounds lo <= size <= hi; cost_scale > 0:
    the typical cost of a point (sets the price overshoots).
    """

    cand: np.ndarray
    cost: np.ndarray
    floor: np.ndarray
    fixed_counts: np.ndarray
    fixed_excess: np.ndarray
    radius: np.ndarray | None
    p0: np.ndarray
    start: np.ndarray
    lo: int
    hi: int
    cost_scale: float


@dataclass(frozen=True)
class SparseSolution:
    """slot (n,): chosen column of cand per active point; prices (K,); gap: final duality gap;
    certified: the assignment is optimal for the full problem; failure: why not ("radius": a
    price must move past its radius, or fixed points would have to move; "floor": a
    non-candidate cluster may have become cheaper; "candidates": the candidate arcs cannot meet
    the bounds; "" when certified); stuck: clusters the ascent could not settle within the
    radius; steps: price-adjustment steps; boundary: points handed to min-cost flow."""

    slot: np.ndarray
    prices: np.ndarray
    gap: float
    certified: bool
    failure: str
    stuck: np.ndarray
    steps: int
    boundary: int


class _Ascent:
    """Mutable state of the price adjustment; internal to ``solve_sparse``."""

    def __init__(self, prob: SparseProblem, eps: float):
        self.cand = prob.cand.astype(np.intp)
        self.cost = prob.cost
        self.lo, self.hi, self.eps = prob.lo, prob.hi, eps
        n, m = self.cand.shape
        k = prob.p0.shape[0]
        self.p = prob.start.astype(np.float64).copy()
        # Moves past the scan radius would leave the certified region: such a cluster is
        # marked stuck instead, and the caller widens the scan.
        self.p_min = prob.p0 - (np.inf if prob.radius is None else prob.radius)
        self.p_max = prob.p0 + (np.inf if prob.radius is None else prob.radius)
        self.fixed = prob.fixed_counts
        self.size = np.zeros(k, dtype=np.int64)
        self.reassign()
        flat = prob.cand.ravel()
        order = np.argsort(flat, kind="stable")  # radix sort on the small-int ids
        self.starts = np.searchsorted(flat[order], np.arange(k + 1))
        self.by_pt = order // m
        self.by_slot = order % m
        self.by_cost = self.cost.ravel()[order]
        self.steps = 0
        self.stuck = np.zeros(k, dtype=bool)

    def reassign(self) -> None:
        """Every point to its cheapest candidate under the current prices."""
        rows = np.arange(self.cand.shape[0])
        self.slot = (self.cost - self.p[self.cand]).argmin(axis=1)
        self.a = self.cand[rows, self.slot]
        self.acost = self.cost[rows, self.slot]
        self.size = self.fixed + np.bincount(self.a, minlength=self.size.shape[0])

    def _move(self, pts: np.ndarray, slots: np.ndarray) -> None:
        old = self.a[pts]
        self.a[pts] = self.cand[pts, slots]
        self.slot[pts] = slots
        self.acost[pts] = self.cost[pts, slots]
        k = self.size.shape[0]
        self.size += np.bincount(self.a[pts], minlength=k) - np.bincount(old, minlength=k)

    def _pull(self, j: int, need: int, cap: float) -> None:
        """Raise p_j (by at most ``cap``) until ``need`` more points take cluster j."""
        e = slice(self.starts[j], self.starts[j + 1])
        pts, slots, cj = self.by_pt[e], self.by_slot[e], self.by_cost[e]
        out = self.a[pts] != j
        pts, slots, cj = pts[out], slots[out], cj[out]
        marg = (cj - self.p[j]) - (self.acost[pts] - self.p[self.a[pts]])
        if pts.size < need:  # not enough candidates: leave j for a wider rescan
            self.stuck[j] = True
            return
        sel = np.argpartition(marg, need - 1)[:need]
        theta = marg[sel].max()
        if theta + self.eps >= cap:  # the price reaches 0: any size in [lo, hi] is optimal
            self.p[j] = 0.0
            sel = np.flatnonzero(marg < cap)
        elif self.p[j] + theta > self.p_max[j]:
            self.stuck[j] = True
            return
        else:
            self.p[j] += theta + self.eps
        self._move(pts[sel], slots[sel])

    def _push(self, j: int, need: int, cap: float) -> None:
        """Lower p_j (by at most ``cap``) until ``need`` of its points leave for their next best."""
        e = slice(self.starts[j], self.starts[j + 1])
        pts, slots = self.by_pt[e], self.by_slot[e]
        mem = self.a[pts] == j
        pts, slots = pts[mem], slots[mem]
        red = self.cost[pts] - self.p[self.cand[pts]]
        red[np.arange(pts.size), slots] = np.inf
        alt = red.argmin(axis=1)
        exit_ = red[np.arange(pts.size), alt] - (self.acost[pts] - self.p[j])
        ok = np.isfinite(exit_)
        if ok.sum() < need:  # too many of j's points are fixed: leave j for a wider rescan
            self.stuck[j] = True
            return
        sel = np.argpartition(np.where(ok, exit_, np.inf), need - 1)[:need]
        theta = exit_[sel].max()
        if theta + self.eps >= cap:
            self.p[j] = 0.0
            sel = np.flatnonzero(exit_ < cap)
        elif self.p[j] - theta < self.p_min[j]:
            self.stuck[j] = True
            return
        else:
            self.p[j] -= theta + self.eps
        self._move(pts[sel], alt[sel])

    def violated(self) -> np.ndarray:
        s, p = self.size, self.p
        return np.flatnonzero(
            ~self.stuck & ((s < self.lo) | (s > self.hi) | ((p > 0) & (s > self.lo)) | ((p < 0) & (s < self.hi)))
        )

    def step(self, j: int) -> None:
        s, p = int(self.size[j]), float(self.p[j])
        if s < self.lo:
            self._pull(j, self.lo - s, np.inf)
        elif s > self.hi:
            self._push(j, s - self.hi, np.inf)
        elif p > 0 and s > self.lo:
            self._push(j, s - self.lo, p)
        elif p < 0 and s < self.hi:
            self._pull(j, self.hi - s, -p)
        else:
            return
        self.steps += 1

    def run(self, max_sweeps: int) -> bool:
        """Sweep over violated clusters until none is left (True) or the budget is spent."""
        for _ in range(max_sweeps):
            todo = self.violated()
            if todo.size == 0:
                return True
            for j in todo:
                self.step(int(j))
        return False


def duality_gap(red: np.ndarray, slot: np.ndarray, prices: np.ndarray, sizes: np.ndarray, lo: int, hi: int) -> float:
    """Primal minus dual objective of a feasible assignment, as a sum of non-negative terms.

    red (n, m): reduced costs c_ij - p_j - min_k (c_ik - p_k); slot (n,): chosen columns;
    sizes (K,): cluster sizes including fixed points.
    """
    r_assigned = red[np.arange(red.shape[0]), slot].sum()
    cs = np.where(prices > 0, prices * (sizes - lo), np.where(prices < 0, -prices * (hi - sizes), 0.0))
    return float(r_assigned + cs.sum())


def _max_excluding(values: np.ndarray, excluded: np.ndarray) -> np.ndarray:
    """Per row of ``excluded`` (n, m) ids: max of ``values`` over ids not in that row."""
    order = np.argsort(-values, kind="stable")[: excluded.shape[1] + 1]
    out = np.full(excluded.shape[0], -np.inf)
    todo = np.ones(excluded.shape[0], dtype=bool)
    for k in order:  # at most m + 1 rounds: among the m + 1 largest one is not excluded
        hit = todo & ~(excluded == k).any(axis=1)
        out[hit] = values[k]
        todo &= ~hit
    return out


def _two_smallest_excluding(values: np.ndarray) -> np.ndarray:
    """out[b] = min over k != b of values[k] (inf when K == 1)."""
    k = values.shape[0]
    out = np.full(k, np.inf)
    if k > 1:
        order = np.argsort(values, kind="stable")[:2]
        out[:] = values[order[0]]
        out[order[0]] = values[order[1]]
    return out


def _certify(prob: SparseProblem, red_min: np.ndarray, prices: np.ndarray, gap: float, tol: float) -> str:
    """ "" when no fixed point and no non-candidate cluster can improve on ``gap``, else the
    failure kind ("radius" or "floor", see ``SparseSolution``).

    A fixed point i of cluster b has, for every k != b, reduced cost
    (v_ik - delta_k) - (v_ib - delta_b) >= z_i + (R_k - delta_k) + (R_b + delta_b) with
    delta = prices - p0; a non-candidate k of an active point has c_ik - p_k >= floor_i - delta_k.
    """
    delta = prices - prob.p0
    has_fixed = (prob.fixed_counts > 0) & np.isfinite(prob.fixed_excess)
    if has_fixed.any():
        r = prob.radius
        slack = prob.fixed_excess + _two_smallest_excluding(r - delta) + r + delta
        if (slack[has_fixed] <= gap + tol).any():
            return "radius"
    if prob.cand.shape[1] < delta.shape[0] and prob.cand.shape[0]:
        slack = prob.floor - red_min - gap - tol
        risky = np.flatnonzero(slack <= delta.max())  # the others pass for any non-candidate
        if risky.size and (slack[risky] <= _max_excluding(delta, prob.cand[risky])).any():
            return "floor"
    return ""


def dual_prices(prob: SparseProblem, slot: np.ndarray, sizes: np.ndarray, tol: float) -> np.ndarray | None:
    """Prices proving a given assignment of ``prob`` optimal for the full problem, or None.

    The conditions are difference constraints p_v - p_u <= w_uv on the K clusters plus a zero
    node: for every active point i in cluster a and candidate k, c_ik - c_ia; for the clusters
    outside its candidates, the bound floor_i + p0_k - c_ia (c_ik >= floor_i + p0_k); for fixed
    points of cluster b, their scan slack z >= fixed_excess_b gives
    excess_b + R_k + R_b + p0_k - p0_b; p_j <= 0 where size_j > lo, p_j >= 0 where size_j < hi.
    Any solution makes every reduced cost of every point non-negative with complementary
    slackness, i.e. a zero duality gap; Bellman-Ford finds one. None on a negative cycle
    (beyond the float slack ``tol``).
    """
    k = sizes.shape[0]
    cand, cost, p0 = prob.cand.astype(np.intp), prob.cost, prob.p0
    rows = np.arange(cand.shape[0])
    a = cand[rows, slot]
    own = cost[rows, slot]
    w = np.full((k + 1, k + 1), np.inf)  # w[u, v] bounds p_v - p_u; node k is the zero node
    np.minimum.at(w, (np.broadcast_to(a[:, None], cand.shape), cand), cost - own[:, None])
    if cand.shape[1] < k and rows.size:
        w[:k, :k] = np.minimum(w[:k, :k], _floor_bounds(a, cand, prob.floor - own, k) + p0[None, :])
    if prob.radius is not None:
        r = prob.radius
        fixed = np.where(prob.fixed_counts > 0, prob.fixed_excess, np.inf)
        w[:k, :k] = np.minimum(w[:k, :k], (fixed + r - p0)[:, None] + (r + p0)[None, :])
    w[np.arange(k), np.arange(k)] = np.inf
    w[k, :k] = np.where(sizes > prob.lo, 0.0, np.inf)
    w[:k, k] = np.where(sizes < prob.hi, 0.0, np.inf)
    # Bellman-Ford from a virtual source joined to every node by 0-weight arcs (d starts at
    # 0 everywhere): the distances satisfy every constraint; shifting them so that the zero
    # node sits at 0 keeps the differences.
    d = np.zeros(k + 1)
    for _ in range(k + 2):
        nd = np.minimum(d, (d[:, None] + w).min(axis=0))
        done = (d - nd).max() <= tol
        d = nd
        if done:
            break
    else:
        return None
    p = d[:k] - d[k]
    pz = np.append(p, 0.0)
    if ((pz[None, :] - pz[:, None]) > w + tol).any():  # every condition, to float slack
        return None
    return p


def _floor_bounds(a: np.ndarray, cand: np.ndarray, slack: np.ndarray, k: int) -> np.ndarray:
    """(K, K): for cluster u and every cluster v, the smallest slack_i over points i of u that
    do not have v as a candidate (inf when none). Only u's FLOOR_DEPTH smallest slacks are
    looked at; a v they all have gets the largest of them (a bound no larger than the truth)."""
    order = np.lexsort((slack, a))
    starts = np.searchsorted(a[order], np.arange(k + 1))
    out = np.full((k, k), np.inf)
    for u in np.flatnonzero(np.diff(starts)):
        top = order[starts[u] : min(starts[u + 1], starts[u] + FLOOR_DEPTH)]
        has = np.zeros((top.size, k), dtype=bool)
        has[np.arange(top.size)[:, None], cand[top]] = True
        first = np.argmin(has, axis=0)  # first of the top points without v
        cut = starts[u + 1] - starts[u] > FLOOR_DEPTH
        out[u] = np.where(has.all(axis=0), slack[top[-1]] if cut else np.inf, slack[top[first]])
    return out


def solve_sparse(prob: SparseProblem, max_sweeps: int = MAX_SWEEPS) -> SparseSolution:
    """Solve ``prob`` exactly on its candidate arcs and certify it for the full problem."""
    n, m = prob.cand.shape
    k = prob.p0.shape[0]
    tol = TOL_REL * max(float(np.abs(prob.cost).max()) if n else 0.0, prob.cost_scale, 1e-300)
    eps_end = EPS_REL * prob.cost_scale
    eps = EPS_START_REL * prob.cost_scale
    if prob.radius is not None:  # warm start: prices only move by about the radius
        eps = min(eps, max(eps_end, EPS_WARM * float(np.median(prob.radius))))
    short = "candidates" if prob.radius is None else "radius"
    st = _Ascent(prob, eps)
    while True:  # eps-scaling: coarse overshoot ends price wars fast, fine overshoot is exact
        st.run(max_sweeps)
        if st.eps <= eps_end:
            break
        st.eps = max(st.eps * EPS_FACTOR, eps_end)
        st.reassign()  # drop the coarse phase's eps-slack: every point back to its best
    cand, p = st.cand, st.p
    stuck = np.flatnonzero(st.stuck)
    if stuck.size:
        return SparseSolution(st.slot, p, np.inf, False, short, stuck, st.steps, 0)

    vals = prob.cost - p[cand]
    red_min = vals.min(axis=1)
    red = vals - red_min[:, None]
    if ((st.size >= prob.lo) & (st.size <= prob.hi)).all():
        gap = duality_gap(red, st.slot, p, st.size, prob.lo, prob.hi)
        allowed = red <= gap + tol
    else:  # sweeps ran out: hand every candidate arc to the min-cost flow
        gap = np.inf
        allowed = np.ones((n, m), dtype=bool)
    free = np.flatnonzero(allowed.sum(axis=1) > 1)
    slot = st.slot.copy()
    if free.size:
        base = st.size - np.bincount(st.a[free], minlength=k)
        sub = min_cost_assignment(cand[free], prob.cost[free], allowed[free], prob.lo - base, prob.hi - base)
        if sub is None:
            return SparseSolution(slot, p, np.inf, False, short, stuck, st.steps, free.size)
        slot[free] = sub
        sizes = prob.fixed_counts + np.bincount(cand[np.arange(n), slot], minlength=k)
        gap = duality_gap(red, slot, p, sizes, prob.lo, prob.hi)
        # The flow fixed the assignment; prices that fit it exactly are a certificate of their
        # own and a better warm start than the ascent's.
        exact = dual_prices(prob, slot, sizes, tol)
        if exact is not None:
            return SparseSolution(slot, exact, 0.0, True, "", stuck, st.steps, int(free.size))
    if not np.isfinite(gap):
        return SparseSolution(slot, p, np.inf, False, short, stuck, st.steps, 0)
    failure = _certify(prob, red_min, p, gap, tol)
    return SparseSolution(slot, p, gap, not failure, failure, stuck, st.steps, int(free.size))


def polish_prices(sol: SparseSolution, prob: SparseProblem) -> SparseSolution:
    """``sol`` with zero-gap prices (``dual_prices``) when they exist; a certified assignment
    is optimal, so they do up to float rounding."""
    n = prob.cand.shape[0]
    k = prob.p0.shape[0]
    sizes = prob.fixed_counts + np.bincount(prob.cand[np.arange(n), sol.slot], minlength=k)
    tol = TOL_REL * max(float(np.abs(prob.cost).max()) if n else 0.0, prob.cost_scale, 1e-300)
    exact = dual_prices(prob, sol.slot, sizes, tol)
    if exact is None:
        return sol
    return SparseSolution(sol.slot, exact, 0.0, sol.certified, sol.failure, sol.stuck, sol.steps, sol.boundary)
