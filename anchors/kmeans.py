"""Size-constrained K-means over normalised trajectories, on numpy or dask.

Input: trajectories (N, T, 3) (T = 20 waypoints of normalised dx, dy, dθ). Features are the T x 2
xy values by default, or all T x 3 with ``use_yaw``. Lloyd iterations alternate the exact
constrained assignment (``assign.assign_blocks``: same optimum as min-cost flow) with the mean
update; prices carry over between iterations so each assignment is warm-started.

Seeding: greedy k-means++ on a random subset of ``init_size`` rows, refined there by
``init_iter`` constrained Lloyd iterations when the data is larger (the large early moves of
centres and prices then cost little), before up to ``max_iter`` iterations on the fit rows.
With ``sample_size`` < N the iterations run on a seeded random sample (size bounds scaled to the
sample) and a final constrained pass assigns all N rows with the full bounds; otherwise they run
on all rows and the final pass makes the labels consistent with the final centres.
Deterministic for a seed: one numpy Generator draws the sample, the k-means++ subset and the
k-means++ choices; every reduction merges block results in block order. Three entry points share
the driver: in-memory rows on a thread pool (``fit_constrained_kmeans``), a dask array
(``fit_constrained_kmeans_dask``) and blocks held by a dask.distributed cluster's workers
(``fit_constrained_kmeans_cluster``, every pass one task per block on the workers); with the
same blocks all three give the same bits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from .assign import Assignment, WarmStart, assign_blocks
from .blocks import DEFAULT_CHUNK_SIZE, ClusterBlocks, DaskBlocks, NumpyBlocks, select_columns, sum_block
from .validate import check_features, check_trajectory_shape, resolve_sizes

DEFAULT_K = 64
DEFAULT_MAX_ITER = 100
DEFAULT_TOL = 1e-4
DEFAULT_INIT_SIZE = 131_072  # rows k-means++ seeds from; its cost is O(init_size K log K F)
DEFAULT_INIT_ITER = 10  # constrained Lloyd iterations refining the seeds on those rows


@dataclass(frozen=True)
class AnchorFit:
    """Result of a constrained K-means fit (all values in normalised units).

    centers (K, F): fitted centres in feature space (F = 2T, or 3T with use_yaw);
    anchors (K, T, 3): anchor trajectories: xy (and θ with use_yaw) from the centres, otherwise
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
    use_yaw: bool
    size_min: int
    size_max: int | None
    n_samples: int
    n_fit: int
    max_iter: int
    tol: float


def feature_columns(horizon: int, use_yaw: bool) -> np.ndarray | None:
    """Columns of a flattened (T, 3) trajectory used as features; None means all of them."""
    if use_yaw:
        return None
    return np.array([3 * t + c for t in range(horizon) for c in (0, 1)], dtype=np.intp)


def storage_dtype(dtype: np.dtype) -> np.dtype:
    """dtype the feature rows are kept in: float32 input stays float32 (half the memory; every
    block function computes in float64 on its block, and float32 -> float64 is exact, so the
    fit equals the fit on a float64 copy bitwise); anything else becomes float64."""
    return np.dtype(np.float32) if np.dtype(dtype) == np.float32 else np.dtype(np.float64)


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
        if total <= 0:  # fewer distinct rows than k: any row will do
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


def _block_moments(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    x = np.ascontiguousarray(rows, dtype=np.float64)
    return x.sum(axis=0), np.einsum("ij,ij->j", x, x), x.shape[0]


def _tolerance(blocks: Any, tol: float) -> float:
    """scikit-learn's convergence threshold: tol x mean feature variance."""
    parts = blocks.map(_block_moments)
    s = sum(p[0] for p in parts)
    ss = sum(p[1] for p in parts)
    n = sum(p[2] for p in parts)
    return float(tol * np.mean(ss / n - (s / n) ** 2))


def _cluster_sums(blocks: Any, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    offs = blocks.offsets
    parts = blocks.map(sum_block, k, per_block=[(labels[offs[i] : offs[i + 1]],) for i in range(len(offs) - 1)])
    # Summed from zero arrays, not sum()'s int 0 (the same bits), so the types are arrays.
    sums = sum((p[0] for p in parts), np.zeros_like(parts[0][0]))
    counts = sum((p[1] for p in parts), np.zeros_like(parts[0][1]))
    return sums, counts


@dataclass(frozen=True)
class _Lloyd:
    centers: np.ndarray
    final: Assignment
    iterations: int
    converged: bool


def _lloyd(
    blocks: Any,
    centers: np.ndarray,
    lo: int,
    hi: int,
    max_iter: int,
    tol: float,
    progress: bool,
    desc: str,
    warm: WarmStart | None = None,
) -> _Lloyd:
    """Lloyd iterations with exact constrained assignments, then a final assignment."""
    tol_abs = _tolerance(blocks, tol)
    converged, it = False, 0
    bar = tqdm(total=max_iter, desc=desc, disable=not progress, leave=False)
    for it in range(1, max_iter + 1):
        a = assign_blocks(blocks, centers, lo, hi, warm, validate=it == 1)
        new = centers.copy()
        full = a.sizes > 0  # an empty cluster (only possible with size_min 0) keeps its centre
        new[full] = a.sums[full] / a.sizes[full, None]
        shift = float(((new - centers) ** 2).sum())
        centers, warm = new, a.warm()
        bar.update(1)
        bar.set_postfix(cost=f"{a.cost:.4g}", scans=a.scans, widen=a.widenings, active=a.active)
        if shift <= tol_abs:
            converged = True
            break
    bar.close()
    final = assign_blocks(blocks, centers, lo, hi, warm, validate=max_iter == 0, exact_prices=True)
    return _Lloyd(centers, final, it, converged)


def _anchors(centers: np.ndarray, theta_mean: np.ndarray | None, horizon: int) -> np.ndarray:
    """(K, T, 3) anchors: xy (and θ when clustered on it) from the centres, else θ means."""
    k = centers.shape[0]
    if theta_mean is None:
        return centers.reshape(k, horizon, 3).copy()
    anchors = np.zeros((k, horizon, 3))
    anchors[:, :, :2] = centers.reshape(k, horizon, 2)
    anchors[:, :, 2] = theta_mean
    return anchors


def _theta_means(raw: Any, labels: np.ndarray, k: int, horizon: int) -> np.ndarray:
    """(K, T) mean θ per cluster over the raw (N, 3T) rows; 0 for an empty cluster."""
    sums, counts = _cluster_sums(raw, labels, k)
    out = np.zeros((k, horizon))
    full = counts > 0
    out[full] = (sums[full] / counts[full, None]).reshape(-1, horizon, 3)[:, :, 2]
    return out


@dataclass(frozen=True)
class _Data:
    """One data set as the driver sees it: blocks over the feature rows (N, F), blocks over the
    raw rows (N, 3T) for θ means (None with use_yaw), a way to pull feature rows by index
    into memory, and a way to make in-memory blocks for a sample."""

    feats: Any
    raw: Any
    take: Any
    make_blocks: Any
    n: int
    horizon: int


def _fit(
    data: _Data,
    k: int,
    size_min: int | None,
    size_max: int | None,
    seed: int,
    sample_size: int | None,
    max_iter: int,
    tol: float,
    use_yaw: bool,
    init_size: int,
    init_iter: int,
    progress: bool,
) -> AnchorFit:
    """Shared driver of the numpy and dask fits."""
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0, got {max_iter}")
    n = data.n
    lo_req = default_size_min(n, k) if size_min is None else size_min
    lo, hi = resolve_sizes(n, k, lo_req, size_max)
    rng = np.random.default_rng(seed)

    if sample_size is not None and sample_size < n:
        if sample_size < k:
            raise ValueError(f"sample_size={sample_size} is smaller than k={k}")
        idx = np.sort(rng.choice(n, size=sample_size, replace=False))
        sample = check_features(data.take(idx))
        fit_blocks, n_fit = data.make_blocks(sample), sample_size
        # Scale the bounds to the sample; floor/ceil keep them feasible there.
        lo_fit, hi_fit = (lo * n_fit) // n, min(n_fit, -(-hi * n_fit // n))
        take_fit = sample.__getitem__
    else:
        fit_blocks, n_fit, lo_fit, hi_fit, take_fit = data.feats, n, lo, hi, data.take

    n_init = min(n_fit, init_size)
    init_idx = np.sort(rng.choice(n_fit, size=n_init, replace=False)) if n_init < n_fit else np.arange(n_fit)
    init_rows = check_features(take_fit(init_idx))
    centers0 = kmeans_plusplus(init_rows, k, rng)
    warm = None
    if init_iter > 0 and n_init < n_fit:
        # Refine the seeding on the k-means++ subset: the big early moves of centres and prices
        # happen there, and the full-data iterations start warm (prices carry over: they depend
        # on the distribution, not on N).
        ref = _lloyd(
            data.make_blocks(init_rows),
            centers0,
            (lo_fit * n_init) // n_fit,
            min(n_init, -(-hi_fit * n_init // n_fit)),
            init_iter,
            tol,
            progress,
            desc=f"anchors init k={k} n={n_init}",
        )
        centers0, warm = ref.centers, WarmStart(ref.final.prices, ref.final.next_radius)

    run = _lloyd(
        fit_blocks, centers0, lo_fit, hi_fit, max_iter, tol, progress, desc=f"anchors k={k} n={n_fit}", warm=warm
    )
    final = run.final
    if fit_blocks is not data.feats:
        final = assign_blocks(
            data.feats,
            run.centers,
            lo,
            hi,
            WarmStart(final.prices, final.next_radius),
            validate=True,
            exact_prices=True,
        )
    theta = None if data.raw is None else _theta_means(data.raw, final.labels, k, data.horizon)
    return AnchorFit(
        centers=run.centers,
        anchors=_anchors(run.centers, theta, data.horizon),
        labels=final.labels,
        prices=final.prices,
        cost=final.cost,
        sizes=final.sizes,
        iterations=run.iterations,
        converged=run.converged,
        k=k,
        seed=seed,
        use_yaw=use_yaw,
        size_min=lo,
        size_max=size_max,
        n_samples=n,
        n_fit=n_fit,
        max_iter=max_iter,
        tol=tol,
    )


def fit_constrained_kmeans(
    X: np.ndarray,
    k: int = DEFAULT_K,
    size_min: int | None = None,
    size_max: int | None = None,
    seed: int = 0,
    sample_size: int | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    *,
    tol: float = DEFAULT_TOL,
    use_yaw: bool = False,
    init_size: int = DEFAULT_INIT_SIZE,
    init_iter: int = DEFAULT_INIT_ITER,
    n_threads: int | None = None,
    progress: bool = False,
) -> AnchorFit:
    """Constrained K-means on in-memory trajectories X (N, T, 3), normalised units.

    size_min defaults to floor(N / (4k)); size_max None means unbounded. sample_size: fit on
    that many random rows, then assign all rows (None: fit on all). tol: stop when the summed
    squared centre shift is <= tol x mean feature variance (scikit-learn's rule). init_size,
    init_iter: see the module docstring (init_iter=0: plain k-means++ seeding). Work is done in
    row blocks of chunk_size on n_threads threads (default: all cores); the feature rows
    (N, F) are copied once, as float32 for float32 X (``storage_dtype``), else as float64.
    progress: tqdm bars on stderr. Raises ValueError for bad shapes, NaN/inf, k > N or
    infeasible size bounds.
    """
    X = np.asarray(X)
    check_trajectory_shape(X.shape)
    n, horizon = X.shape[0], X.shape[1]
    rows = X.reshape(n, 3 * horizon)
    cols = feature_columns(horizon, use_yaw)
    feats = np.ascontiguousarray(rows if cols is None else rows[:, cols], dtype=storage_dtype(X.dtype))

    def make_blocks(a: np.ndarray) -> NumpyBlocks:
        return NumpyBlocks(a, chunk_size, n_threads)

    data = _Data(
        feats=make_blocks(feats),
        raw=None if use_yaw else make_blocks(rows),
        take=feats.__getitem__,
        make_blocks=make_blocks,
        n=n,
        horizon=horizon,
    )
    return _fit(data, k, size_min, size_max, seed, sample_size, max_iter, tol, use_yaw, init_size, init_iter, progress)


def fit_constrained_kmeans_dask(
    X: Any,
    k: int = DEFAULT_K,
    size_min: int | None = None,
    size_max: int | None = None,
    seed: int = 0,
    sample_size: int | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    *,
    tol: float = DEFAULT_TOL,
    use_yaw: bool = False,
    init_size: int = DEFAULT_INIT_SIZE,
    init_iter: int = DEFAULT_INIT_ITER,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    scheduler: Any = None,
    progress: bool = False,
) -> AnchorFit:
    """``fit_constrained_kmeans`` for a dask array X (N, T, 3), e.g. larger than memory.

    Every pass over all rows is one dask graph over X's row chunks (per-block partial sums,
    counts and boundary selections, merged in block order on the client); it runs on the active
    dask.distributed client if there is one, else on ``scheduler``. A sample (sample_size) is
    pulled into memory and fitted with numpy blocks of chunk_size rows. With sample_size None and
    row chunks equal to chunk_size the result equals fit_constrained_kmeans bitwise.
    """
    check_trajectory_shape(X.shape)
    n, horizon = int(X.shape[0]), int(X.shape[1])
    rows = X.rechunk({1: -1, 2: -1}).reshape(n, 3 * horizon)
    cols = feature_columns(horizon, use_yaw)
    feats = (rows if cols is None else rows[:, cols]).astype(np.float64)

    def take(idx: np.ndarray) -> np.ndarray:
        return np.asarray(feats[idx].compute(scheduler=scheduler))

    data = _Data(
        feats=DaskBlocks(feats, scheduler),
        raw=None if use_yaw else DaskBlocks(rows, scheduler),
        take=take,
        make_blocks=lambda a: NumpyBlocks(a, chunk_size),
        n=n,
        horizon=horizon,
    )
    return _fit(data, k, size_min, size_max, seed, sample_size, max_iter, tol, use_yaw, init_size, init_iter, progress)


def _dtype_of(rows: np.ndarray) -> np.dtype:
    return rows.dtype


def fit_constrained_kmeans_cluster(
    client: Any,
    traj_blocks: Sequence[Any],
    block_rows: Sequence[int],
    horizon: int,
    k: int = DEFAULT_K,
    size_min: int | None = None,
    size_max: int | None = None,
    seed: int = 0,
    sample_size: int | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    *,
    tol: float = DEFAULT_TOL,
    use_yaw: bool = False,
    init_size: int = DEFAULT_INIT_SIZE,
    init_iter: int = DEFAULT_INIT_ITER,
    progress: bool = False,
) -> AnchorFit:
    """``fit_constrained_kmeans`` for trajectories held by a dask.distributed cluster.

    traj_blocks[i]: a future of block i's rows (n_i, 3 * horizon), float32 or float64, in row
    order; block_rows: the n_i, each chunk_size but the last (NumpyBlocks' blocks, so the fit
    equals ``fit_constrained_kmeans`` of the concatenated rows bitwise). Every pass over the
    rows is one task per block on the workers (``blocks.ClusterBlocks``): the rows and each
    block's scan state stay there; the driver merges per-block summaries in block order, solves
    the sparse problem and pulls only the rows it needs (the k-means++ subset, a sample, the
    few active rows that change cluster). Raises ValueError on a block layout other than that.
    """
    rows_n = [int(r) for r in block_rows]
    if not rows_n or any(r != chunk_size for r in rows_n[:-1]) or not 0 < rows_n[-1] <= chunk_size:
        raise ValueError(f"blocks must hold {chunk_size} rows each (the last at most that), got {rows_n[:4]}...")
    n = sum(rows_n)
    check_trajectory_shape((n, horizon, 3))
    raw = ClusterBlocks(client, traj_blocks, rows_n)
    dtype = storage_dtype(raw.pull(_dtype_of, raw.futures[:1])[0])
    feats = raw.derive(select_columns, feature_columns(horizon, use_yaw), dtype)
    data = _Data(
        feats=feats,
        raw=None if use_yaw else raw,
        take=feats.take,
        make_blocks=lambda a: NumpyBlocks(a, chunk_size),
        n=n,
        horizon=horizon,
    )
    return _fit(data, k, size_min, size_max, seed, sample_size, max_iter, tol, use_yaw, init_size, init_iter, progress)


def scatter_blocks(client: Any, X: np.ndarray, chunk_size: int = DEFAULT_CHUNK_SIZE) -> tuple[list, list[int]]:
    """In-memory trajectories X (N, T, 3) as (futures, row counts) of chunk_size-row blocks of
    (rows, 3T) on the cluster's workers, spread over them (for ``fit_constrained_kmeans_cluster``)."""
    n = X.shape[0]
    rows = np.asarray(X).reshape(n, -1)
    parts = [np.ascontiguousarray(rows[s : s + chunk_size]) for s in range(0, n, chunk_size)]
    # hash=False: fresh keys, so releasing an earlier scatter of equal rows cannot cancel these
    return client.scatter(parts, hash=False), [p.shape[0] for p in parts]
