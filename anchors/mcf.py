"""Exact capacitated assignment of a (small) set of points by min-cost flow (OR-Tools).

``min_cost_assignment(cand, cost, allowed, lo, hi)`` assigns each of n points to one of its allowed
candidate clusters so that cluster j receives between lo_j and hi_j points and the total cost is
minimal. OR-Tools' SimpleMinCostFlow is exact on integer costs, so costs are shifted per row (each
point uses exactly one arc, so a per-row constant does not change the optimum) and quantised to
``QUANT_LEVELS`` steps of the largest shifted cost: the returned assignment is optimal up to
n * range / QUANT_LEVELS in total cost. Identical rows (duplicate trajectories are common: stops)
become one supply node, so the graph has one node per distinct row.
"""

from __future__ import annotations

import numpy as np
from ortools.graph.python.min_cost_flow import SimpleMinCostFlow

# 2^31 steps; OR-Tools' cost scaling multiplies costs by about the node count, which stays far
# below int64 overflow for any graph that fits in memory.
QUANT_LEVELS = float(2**31)


def min_cost_assignment(
    cand: np.ndarray, cost: np.ndarray, allowed: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray | None:
    """Optimal slot (column of ``cand``) per point, or None when the bounds cannot be met.

    cand: (n, m) cluster ids; cost: (n, m) float64; allowed: (n, m) bool, at least one per row;
    lo, hi: (K,) int bounds on how many of these n points each cluster receives.
    Among equal-cost solutions, identical rows are split in index order (deterministic).
    """
    n, m = cand.shape
    k = lo.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.intp) if (lo <= 0).all() else None
    shifted = np.where(allowed, cost, np.inf)
    shifted = shifted - shifted.min(axis=1, keepdims=True)
    top = float(np.max(shifted, where=allowed, initial=0.0))
    scale = QUANT_LEVELS / top if top > 0 else 1.0
    q = np.where(allowed, np.rint(np.where(allowed, shifted, 0.0) * scale), 0).astype(np.int64)
    keys = np.concatenate([np.where(allowed, cand, -1).astype(np.int64), q], axis=1)
    uniq, first, inverse, weight = np.unique(keys, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    g_rows, g_slots = np.nonzero(allowed[first])
    u = uniq.shape[0]
    sink = u + k

    lo_c = np.maximum(lo, 0).astype(np.int64)
    if lo_c.sum() > n or (hi < lo_c).any():
        return None
    heads = u + cand[first[g_rows], g_slots].astype(np.int64)
    tails = np.concatenate([g_rows, u + np.arange(k)]).astype(np.int32)
    heads = np.concatenate([heads, np.full(k, sink)]).astype(np.int32)
    caps = np.concatenate([weight[g_rows], np.minimum(hi, n) - lo_c]).astype(np.int64)
    costs = np.concatenate([q[first[g_rows], g_slots], np.zeros(k, np.int64)])

    flow = SimpleMinCostFlow()
    flow.add_arcs_with_capacity_and_unit_cost(tails, heads, caps, costs)
    supplies = np.concatenate([weight, -lo_c, [-(n - lo_c.sum())]]).astype(np.int64)
    flow.set_nodes_supplies(np.arange(u + k + 1, dtype=np.int32), supplies)
    status = flow.solve()
    if status == flow.INFEASIBLE:
        return None
    if status != flow.OPTIMAL:
        raise RuntimeError(f"min-cost flow failed with status {status}")
    f = flow.flows(np.arange(g_rows.size, dtype=np.int32))

    # Arcs are in (group, slot) order, so repeating each arc's slot by its flow lists the slots
    # of group 0's members, then group 1's, ...; members are taken in index order.
    slot_seq = np.repeat(g_slots, f)
    members = np.argsort(inverse, kind="stable")
    out = np.empty(n, dtype=np.intp)
    out[members] = slot_seq
    return out
