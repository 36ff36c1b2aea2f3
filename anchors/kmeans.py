"""Size-constrained K-means over normalised trajectories, on numpy or dask.

Input: trajectories (N, T, 3) (T = 20 waypoints of normalised dx, dy, dθ). Features are the T x 2
xy values by default, or all T x 3 with ``use_theta``. Lloyd iterations alternate the exact
constrained assignment (``assign.assign_blocks``: same optimum as min-cost flow) with the mean
update; prices carry over between iterations so each assignment is warm-started.

With ``sample_size`` < N the iterations run on a seeded random sample (size bounds scaled to the
sample) and a final constrained pass assigns all N rows with the full bounds; otherwise they run
on all rows and the final pass makes the labels consistent with the final centres.
Deterministic for a seed: one numpy Generator draws the sample, the k-means++ subset and the
k-means++ choices; every reduction merges block results in block order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from .assign import Assignment, assign_blocks
from .blocks import DEFAULT_CHUNK_SIZE, DaskBlocks, NumpyBlocks, sum_block
from .validate import check_features, check_trajectory_shape, resolve_sizes

DEFAULT_K = 64
DEFAULT_MAX_ITER = 100
DEFAULT_TOL = 1e-4
DEFAULT_INIT_SIZE = 131_072   # rows k-means++ seeds from; its cost is O(init_size K log K F)


@dataclass(frozen=True)
class AnchorFit:
    """Result of a constrained K-means fit (all values in normalised units).

    centers (K, F): fitted centres in feature space (F = 2T, or 3T with use_theta);
    anchors (K, T, 3): anchor trajectories: xy (and θ with use_theta) from the centres, otherwise
      θ is the mean θ of each anchor's members in the final assignment (0 for an empty cluster);
    labels (N,): constrained assignment of every input row; prices (K,): its dual prices;
    cost: sum of squared feature distances of the final assignment; sizes (K,): cluster sizes;
    iterations: Lloyd iterations run; converged: centre shift reached tol before max_iter;
    size_min/size_max: bounds applied to the N rows (size_max None: unbounded);
    n_fit: rows the iterations ran on (N, or the sample size).
    """

    centers: np.ndarray
    anchors: np.ndarray
    labels: np.ndarray
    prices: np.ndarray
    cost: float
    sizes: np.ndarray
    iterations: int
    converged: bool
    k: int
    seed: int
    use_theta: bool
    size_min: int
    size_max: int | None
    n_samples: int
    n_fit: int
    max_iter: int
    tol: float


def feature_columns(horizon: int, use_theta: bool) -> np.ndarray | None:
    """Columns of a flattened (T, 3) trajectory used as features; None means all of them."""
    if use_theta:
        return None
    return np.array([3 * t + c for t in range(horizon) for c in (0, 1)], dtype=np.intp)


def default_size_min(n: int, k: int) -> int:
    """floor(N / (4K)): no anchor may stand for less than a quarter of an even share."""
    return n // (4 * k)


def kmeans_plusplus(X: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding (2 + ln k trials per centre, as scikit-learn) on rows X (n, F)."""
    n = X.shape[0]
    trials = 2 + int(np.log(k))
    xx = np.einsum("ij,ij->i", X, X)
    centers = np.empty((k, X.shape[1]))
    first = int(rng.integers(n))
    centers[0] = X[first]
    closest = np.maximum(xx - 2 * X @ X[first] + xx[first], 0.0)
    for c in range(1, k):
        total = closest.sum()
        if total <= 0:   # fewer distinct rows than k: any row will do
            pick = np.array([int(rng.integers(n))])
        else:
            pick = np.searchsorted(np.cumsum(closest), rng.random(trials) * total)
            pick = np.minimum(pick, n - 1)
        d = np.maximum(xx[None, :] - 2 * X[pick] @ X.T + xx[pick, None], 0.0)
        d = np.minimum(closest[None, :], d)
        best = int(np.argmin(d.sum(axis=1)))
        centers[c] = X[pick[best]]
        closest = d[best]
    return centers


def _block_moments(rows: np.ndarray, cols: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
    x = np.asarray(rows, dtype=np.float64)
    x = x if cols is None else x[:, cols]
    return x.sum(axis=0), np.einsum("ij,ij->j", x, x), x.shape[0]


def _tolerance(blocks: Any, cols: np.ndarray | None, tol: float) -> float:
    """scikit-learn's convergence threshold: tol x mean feature variance."""
    parts = blocks.map(_block_moments, cols)
    s = sum(p[0] for p in parts)
    ss = sum(p[1] for p in parts)
    n = sum(p[2] for p in parts)
    return float(tol * np.mean(ss / n - (s / n) ** 2))


def _cluster_sums(blocks: Any, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    offs = blocks.offsets
    parts = blocks.map(sum_block, k, per_block=[(labels[offs[i]:offs[i + 1]],)
                                                for i in range(len(offs) - 1)])
    return sum(p[0] for p in parts), sum(p[1] for p in parts)


@dataclass(frozen=True)
class _Lloyd:
    centers: np.ndarray
    final: Assignment
    iterations: int
    converged: bool


def _lloyd(blocks: Any, cols: np.ndarray | None, centers: np.ndarray, lo: int, hi: int,
           max_iter: int, tol: float, progress: bool, desc: str) -> _Lloyd:
    k = centers.shape[0]
    tol_abs = _tolerance(blocks, cols, tol)
    prices, radius, converged, it = None, None, False, 0
    bar = tqdm(total=max_iter, desc=desc, disable=not progress, leave=False)
    for it in range(1, max_iter + 1):
        a = assign_blocks(blocks, cols, centers, lo, hi, prices=prices, radius=radius,
                          validate=it == 1)
        sums, counts = _cluster_sums(blocks, a.labels, k)
        new = centers.copy()
        full = counts > 0   # an empty cluster (only possible with size_min 0) keeps its centre
        feat = sums if cols is None else sums[:, cols]
        new[full] = feat[full] / counts[full, None]
        shift = float(((new - centers) ** 2).sum())
        centers, prices, radius = new, a.prices, a.next_radius
        bar.update(1)
        bar.set_postfix(cost=f"{a.cost:.4g}", scans=a.passes, active=a.active)
        if shift <= tol_abs:
            converged = True
            break
    bar.close()
    final = assign_blocks(blocks, cols, centers, lo, hi, prices=prices, radius=radius,
                          validate=max_iter == 0)
    return _Lloyd(centers, final, it, converged)


def _anchors(centers: np.ndarray, sums: np.ndarray, counts: np.ndarray, horizon: int,
             use_theta: bool) -> np.ndarray:
    k = centers.shape[0]
    if use_theta:
        return centers.reshape(k, horizon, 3).copy()
    anchors = np.zeros((k, horizon, 3))
    anchors[:, :, :2] = centers.reshape(k, horizon, 2)
    full = counts > 0
    anchors[full, :, 2] = (sums[full] / counts[full, None]).reshape(-1, horizon, 3)[:, :, 2]
    return anchors


def _fit(full: Any, fit_rows: Any, take_rows: Any, n: int, horizon: int, k: int,
         size_min: int | None, size_max: int | None, seed: int, sample_size: int | None,
         max_iter: int, tol: float, use_theta: bool, init_size: int, progress: bool,
         make_blocks: Any) -> AnchorFit:
    """Shared driver. full: blocks over all rows; take_rows(idx) -> numpy rows (len(idx), 3T)."""
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0, got {max_iter}")
    lo_req = default_size_min(n, k) if size_min is None else size_min
    lo, hi = resolve_sizes(n, k, lo_req, size_max)
    cols = feature_columns(horizon, use_theta)
    rng = np.random.default_rng(seed)

    if sample_size is not None and sample_size < n:
        if sample_size < k:
            raise ValueError(f"sample_size={sample_size} is smaller than k={k}")
        idx = np.sort(rng.choice(n, size=sample_size, replace=False))
        sample = check_features(take_rows(idx))
        fit_blocks = make_blocks(sample)
        n_fit = sample_size
        # Scale the bounds to the sample; floor/ceil keep them feasible there.
        lo_fit = (lo * n_fit) // n
        hi_fit = min(n_fit, -(-hi * n_fit // n))
    else:
        fit_blocks, n_fit, lo_fit, hi_fit = full, n, lo, hi

    n_init = min(n_fit, init_size)
    init_idx = np.sort(rng.choice(n_fit, size=n_init, replace=False)) if n_init < n_fit \
        else np.arange(n_fit)
    init_raw = fit_rows(fit_blocks, init_idx)
    init = check_features(init_raw if cols is None else init_raw[:, cols])
    centers0 = kmeans_plusplus(init, k, rng)

    run = _lloyd(fit_blocks, cols, centers0, lo_fit, hi_fit, max_iter, tol, progress,
                 desc=f"anchors k={k} n={n_fit}")
    final = run.final
    if fit_blocks is not full:
        final = assign_blocks(full, cols, run.centers, lo, hi, prices=final.prices,
                              radius=final.next_radius, validate=True)
    sums, counts = _cluster_sums(full, final.labels, k)
    return AnchorFit(centers=run.centers, anchors=_anchors(run.centers, sums, counts, horizon,
                                                            use_theta),
                     labels=final.labels, prices=final.prices, cost=final.cost,
                     sizes=final.sizes, iterations=run.iterations, converged=run.converged,
                     k=k, seed=seed, use_theta=use_theta, size_min=lo, size_max=size_max,
                     n_samples=n, n_fit=n_fit, max_iter=max_iter, tol=tol)


def fit_constrained_kmeans(X: np.ndarray, k: int = DEFAULT_K, size_min: int | None = None,
                           size_max: int | None = None, seed: int = 0,
                           sample_size: int | None = None, max_iter: int = DEFAULT_MAX_ITER,
                           chunk_size: int = DEFAULT_CHUNK_SIZE, *, tol: float = DEFAULT_TOL,
                           use_theta: bool = False, init_size: int = DEFAULT_INIT_SIZE,
                           n_threads: int | None = None, progress: bool = False) -> AnchorFit:
    """Constrained K-means on in-memory trajectories X (N, T, 3), normalised units.

    size_min defaults to floor(N / (4k)); size_max None means unbounded. sample_size: fit on
    that many random rows, then assign all rows (None: fit on all). tol: stop when the summed
    squared centre shift is <= tol x mean feature variance (scikit-learn's rule). Work is done
    in row blocks of chunk_size on n_threads threads. Raises ValueError for bad shapes, NaN/inf,
    k > N or infeasible size bounds.
    """
    X = np.asarray(X)
    check_trajectory_shape(X.shape)
    n, horizon = X.shape[0], X.shape[1]
    rows = X.reshape(n, 3 * horizon)

    def make_blocks(a: np.ndarray) -> NumpyBlocks:
        return NumpyBlocks(a, chunk_size, n_threads)

    full = make_blocks(rows)
    return _fit(full, lambda b, idx: np.asarray(b.rows[idx], dtype=np.float64),
                lambda idx: rows[idx], n, horizon, k, size_min, size_max, seed, sample_size,
                max_iter, tol, use_theta, init_size, progress, make_blocks)


def fit_constrained_kmeans_dask(X: Any, k: int = DEFAULT_K, size_min: int | None = None,
                                size_max: int | None = None, seed: int = 0,
                                sample_size: int | None = None,
                                max_iter: int = DEFAULT_MAX_ITER, *, tol: float = DEFAULT_TOL,
                                use_theta: bool = False, init_size: int = DEFAULT_INIT_SIZE,
                                chunk_size: int = DEFAULT_CHUNK_SIZE, scheduler: Any = None,
                                progress: bool = False) -> AnchorFit:
    """``fit_constrained_kmeans`` for a dask array X (N, T, 3), e.g. larger than memory.

    Every pass over all rows is one dask graph over X's row chunks (per-block partial sums,
    counts and boundary selections, merged in block order on the client); runs on the active
    dask.distributed client if there is one, else on ``scheduler``. A sample (sample_size) is
    pulled into memory and fitted with numpy blocks of chunk_size rows. With sample_size None and
    row chunks equal to chunk_size the result equals fit_constrained_kmeans bitwise.
    """
    check_trajectory_shape(X.shape)
    n, horizon = int(X.shape[0]), int(X.shape[1])
    rows = X.rechunk({1: -1, 2: -1}).reshape(n, 3 * horizon)
    full = DaskBlocks(rows, scheduler)

    def fit_rows(blocks: Any, idx: np.ndarray) -> np.ndarray:
        if isinstance(blocks, DaskBlocks):
            return np.asarray(blocks.rows[idx].compute(scheduler=scheduler), dtype=np.float64)
        return np.asarray(blocks.rows[idx], dtype=np.float64)

    return _fit(full, fit_rows,
                lambda idx: np.asarray(rows[idx].compute(scheduler=scheduler)), n, horizon, k,
                size_min, size_max, seed, sample_size, max_iter, tol, use_theta, init_size,
                progress, lambda a: NumpyBlocks(a, chunk_size))
