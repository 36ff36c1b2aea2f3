"""The constrained assignment equals the exact min-cost-flow optimum (OR-Tools as oracle)."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ortools.graph.python.min_cost_flow import SimpleMinCostFlow
from threadpoolctl import threadpool_info

from fleetdata.anchors.assign import WarmStart, assign_blocks, constrained_assign
from fleetdata.anchors.blocks import NumpyBlocks

REL = 1e-6
DUAL_REL = 1e-4  # prices are exact duals when found, else eps-optimal (eps ~ 1e-5 x cost/row)


def sqdist(X, C):
    return ((X[:, None, :] - C[None, :, :]) ** 2).sum(axis=2)


def oracle_cost(X, C, lo, hi):
    """Optimal cost of the size-constrained assignment by min-cost flow over all N x K arcs."""
    D = sqdist(X, C)
    n, k = D.shape
    q = np.rint(D * (2.0**40 / D.max() if D.max() > 0 else 1.0)).astype(np.int64)
    flow = SimpleMinCostFlow()
    tails = np.concatenate([np.repeat(np.arange(n), k), n + np.arange(k)]).astype(np.int32)
    heads = np.concatenate([n + np.tile(np.arange(k), n), np.full(k, n + k)]).astype(np.int32)
    caps = np.concatenate([np.ones(n * k), np.full(k, hi - lo)]).astype(np.int64)
    costs = np.concatenate([q.ravel(), np.zeros(k)]).astype(np.int64)
    flow.add_arcs_with_capacity_and_unit_cost(tails, heads, caps, costs)
    supplies = np.concatenate([np.ones(n), np.full(k, -lo), [-(n - lo * k)]]).astype(np.int64)
    flow.set_nodes_supplies(np.arange(n + k + 1, dtype=np.int32), supplies)
    assert flow.solve() == flow.OPTIMAL
    labels = flow.flows(np.arange(n * k, dtype=np.int32)).reshape(n, k).argmax(axis=1)
    return D[np.arange(n), labels].sum()


def check_optimal(X, C, lo, hi, labels, prices=None):
    n, k = X.shape[0], C.shape[0]
    sizes = np.bincount(labels, minlength=k)
    assert sizes.min() >= lo and sizes.max() <= hi
    D = sqdist(X, C)
    ours = D[np.arange(n), labels].sum()
    ref = oracle_cost(X, C, lo, hi)
    assert abs(ours - ref) <= REL * max(ref, 1e-12), (ours, ref)
    if prices is not None:  # the prices are near-optimal duals: a lower bound close to it
        dual = (D - prices).min(axis=1).sum() + np.where(prices > 0, lo * prices, hi * prices).sum()
        assert dual <= ours + REL * max(ours, 1e-12)
        assert ours - dual <= DUAL_REL * max(ours, 1e-12)


def random_case(rng):
    n = int(rng.integers(5, 250))
    k = int(rng.integers(1, min(n, 12) + 1))
    X = rng.normal(size=(n, int(rng.integers(1, 5))))
    if rng.random() < 0.5:
        X = np.round(X)  # many exact ties
    C = X[rng.choice(n, k, replace=False)] + 0.1 * rng.normal(size=(k, X.shape[1]))
    lo = int(rng.integers(0, n // k + 1))
    hi = n if rng.random() < 0.5 else int(rng.integers(max(lo, -(-n // k)), n + 1))
    return X, C, lo, hi


def test_matches_min_cost_flow_on_random_cases():
    rng = np.random.default_rng(1)
    for _ in range(80):
        X, C, lo, hi = random_case(rng)
        labels, prices = constrained_assign(X, C, lo, hi, chunk_size=int(rng.integers(1, 120)))
        check_optimal(X, C, lo, hi, labels, prices)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_matches_min_cost_flow_property(data):
    n = data.draw(st.integers(2, 30))
    k = data.draw(st.integers(1, min(n, 6)))
    f = data.draw(st.integers(1, 3))
    vals = st.integers(-3, 3) if data.draw(st.booleans()) else st.floats(-2, 2, allow_nan=False, width=32)
    X = np.array(data.draw(st.lists(st.lists(vals, min_size=f, max_size=f), min_size=n, max_size=n)), dtype=np.float64)
    C = np.array(data.draw(st.lists(st.lists(vals, min_size=f, max_size=f), min_size=k, max_size=k)), dtype=np.float64)
    lo = data.draw(st.integers(0, n // k))
    hi = data.draw(st.one_of(st.none(), st.integers(max(lo, -(-n // k)), n)))
    labels, prices = constrained_assign(X, C, lo, hi, chunk_size=data.draw(st.integers(1, 50)))
    check_optimal(X, C, lo, n if hi is None else hi, labels, prices)


def test_duplicate_rows_are_split_exactly():
    # 300 identical "stop" rows that two clusters must share, plus a few movers.
    rng = np.random.default_rng(2)
    X = np.concatenate([np.zeros((300, 3)), rng.normal(size=(60, 3))])
    C = np.array([[0.05, 0, 0], [-0.05, 0, 0], [2, 2, 2], [-2, -2, -2]])
    labels, prices = constrained_assign(X, C, size_min=80, size_max=200)
    check_optimal(X, C, 80, 200, labels, prices)


def test_warm_starts_with_narrow_radius_stay_exact():
    # Bad prices and a tiny radius force widenings and full rescans; the result stays optimal.
    rng = np.random.default_rng(3)
    X = rng.normal(size=(3000, 4))
    C = X[rng.choice(3000, 16, replace=False)]
    lo, hi = 3000 // 32, 3000
    for prices, radius in [
        (np.zeros(16), np.full(16, 1e-9)),
        (rng.random(16), np.full(16, 1e-3)),
        (rng.random(16), None),
    ]:
        res = assign_blocks(NumpyBlocks(X, 257), C, lo, hi, WarmStart(prices, radius), n_cand=3)
        check_optimal(X, C, lo, hi, res.labels)
        assert np.isclose(res.cost, sqdist(X, C)[np.arange(3000), res.labels].sum(), rtol=1e-12)
        sums = np.stack([X[res.labels == j].sum(axis=0) for j in range(16)])
        assert np.allclose(res.sums, sums, rtol=1e-12, atol=1e-9)


def test_labels_do_not_depend_on_chunking():
    # Float sums differ in the last bits between chunkings, and with them the price overshoot
    # eps, so the (eps-optimal) prices may differ by about eps; the labels do not.
    rng = np.random.default_rng(4)
    X = np.round(rng.normal(size=(2000, 3)), 1)
    C = X[rng.choice(2000, 10, replace=False)]
    runs = [constrained_assign(X, C, 150, 260, chunk_size=c) for c in (7, 300, 5000)]
    for labels, prices in runs[1:]:
        assert np.array_equal(labels, runs[0][0])
        assert np.allclose(prices, runs[0][1], rtol=0, atol=1e-5)  # eps-optimal duals


@pytest.mark.parametrize(
    "n,k,lo,hi,msg",
    [
        (5, 6, 0, None, "more than"),
        (10, 3, 4, None, "size_min"),
        (10, 3, 0, 3, "size_max"),
        (10, 3, 3, 2, "size_max"),
        (10, 3, -1, None, "size_min"),
    ],
)
def test_infeasible_sizes_raise(n, k, lo, hi, msg):
    X = np.arange(2.0 * n).reshape(n, 2)
    with pytest.raises(ValueError, match=msg):
        constrained_assign(X, X[:k] if k <= n else np.zeros((k, 2)), lo, hi)


def test_bad_input_raises():
    X = np.ones((10, 2))
    with pytest.raises(ValueError, match="NaN"):
        constrained_assign(np.where(np.arange(20).reshape(10, 2) == 7, np.nan, X), X[:2])
    with pytest.raises(ValueError, match="centers"):
        constrained_assign(X, np.ones((2, 3)))
    with pytest.raises(ValueError, match="shape"):
        constrained_assign(np.ones(10), X[:2])


def test_block_passes_run_blas_on_one_thread_and_restore_it():
    """Each block pass gets one BLAS thread (the blocks supply the parallelism), every pass, and
    the process's BLAS threads are as they were afterwards."""

    def blas_threads(*_):
        return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})

    before = blas_threads()
    blocks = NumpyBlocks(np.zeros((10, 2)), chunk_size=4, n_threads=2)
    for _ in range(3):
        assert blocks.keep(blas_threads) == [[1]] * 3
    assert blas_threads() == before
