"""Benchmark: our constrained K-means against scikit-learn KMeans and k-means-constrained.

``run_bench(sizes, seed)`` generates synthetic normalised trajectories (``synthetic``), clusters
their 20 x 2 xy features into K=64 with each method and returns one JSON-ready dict:
- ours_s / sklearn_s: N -> seconds (wall clock) for every size; kmc_s_2e4: k-means-constrained
  at the smallest size only (it solves a min-cost flow with N x K arcs per iteration);
- ours_vs_sklearn_1e6: our time over scikit-learn's at the largest size; kmc_vs_ours_2e4:
  k-means-constrained's time over ours at the smallest size;
- min_cluster (per method and N) and min_cluster_ok: every run of ours honoured size_min;
- cost (per method and N): the fitted objective, so speed is not bought with quality;
- settings: what each method was asked to do.
All three get the same K, size bound (ours and k-means-constrained), n_init=1, k-means++ seeding,
max_iter and tol (scikit-learn's rule: summed squared centre shift <= tol x mean variance), and
all CPU cores. Sizes are run smallest first; each method on a size sees the same array.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Sequence

import numpy as np

from .kmeans import DEFAULT_INIT_SIZE, default_size_min, fit_constrained_kmeans
from .synthetic import synthetic_trajectories

K = 64
MAX_ITER = 100
TOL = 1e-4
FULL_SIZES = (20_000, 100_000, 1_000_000)
QUICK_SIZES = (2_000, 5_000, 10_000)


def _features(traj: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(traj[:, :, :2].reshape(traj.shape[0], -1))


def _time(fn: Any) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _ours(traj: np.ndarray, seed: int, progress: bool) -> tuple[float, dict]:
    secs, fit = _time(lambda: fit_constrained_kmeans(traj, K, seed=seed, max_iter=MAX_ITER,
                                                     tol=TOL, progress=progress))
    return secs, {"min_cluster": int(fit.sizes.min()), "cost": fit.cost,
                  "iterations": fit.iterations, "size_min": fit.size_min,
                  "ok": bool(fit.sizes.min() >= fit.size_min)}


def _sklearn(feats: np.ndarray, seed: int) -> tuple[float, dict]:
    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=K, init="k-means++", n_init=1, max_iter=MAX_ITER, tol=TOL,
                algorithm="lloyd", random_state=seed)
    secs, km = _time(lambda: km.fit(feats))
    return secs, {"min_cluster": int(np.bincount(km.labels_, minlength=K).min()),
                  "cost": float(km.inertia_), "iterations": int(km.n_iter_)}


def _kmc(feats: np.ndarray, seed: int, size_min: int) -> tuple[float, dict]:
    from k_means_constrained import KMeansConstrained

    km = KMeansConstrained(n_clusters=K, size_min=size_min, init="k-means++", n_init=1,
                           max_iter=MAX_ITER, tol=TOL, random_state=seed, n_jobs=1)
    secs, km = _time(lambda: km.fit(feats))
    labels = km.labels_
    cost = float(((feats - km.cluster_centers_[labels]) ** 2).sum())
    return secs, {"min_cluster": int(np.bincount(labels, minlength=K).min()), "cost": cost,
                  "iterations": int(getattr(km, "n_iter_", -1))}


def run_bench(sizes: Sequence[int] = FULL_SIZES, seed: int = 0, kmc: bool = True,
              progress: bool = False) -> dict:
    """Run every method on every size (k-means-constrained on the smallest only); see module."""
    sizes = sorted(int(n) for n in sizes)
    ours_s, sk_s, detail = {}, {}, {"ours": {}, "sklearn": {}, "kmc": {}}
    kmc_s = None
    for n in sizes:
        traj = synthetic_trajectories(n, seed)
        feats = _features(traj)
        ours_s[str(n)], detail["ours"][str(n)] = _ours(traj, seed, progress)
        sk_s[str(n)], detail["sklearn"][str(n)] = _sklearn(feats, seed)
        if kmc and n == sizes[0]:
            kmc_s, detail["kmc"][str(n)] = _kmc(feats, seed, default_size_min(n, K))
    small, large = str(sizes[0]), str(sizes[-1])
    return {
        "ours_s": ours_s,
        "sklearn_s": sk_s,
        "kmc_s_2e4": kmc_s,
        "ours_vs_sklearn_1e6": ours_s[large] / sk_s[large],
        "kmc_vs_ours_2e4": None if kmc_s is None else kmc_s / ours_s[small],
        "min_cluster_ok": all(d["ok"] for d in detail["ours"].values()),
        "min_cluster": {m: {n: d["min_cluster"] for n, d in v.items()} for m, v in detail.items()},
        "cost": {m: {n: d["cost"] for n, d in v.items()} for m, v in detail.items()},
        "iterations": {m: {n: d["iterations"] for n, d in v.items()} for m, v in detail.items()},
        "sizes": sizes,
        "ratio_sizes": {"ours_vs_sklearn_1e6": int(large), "kmc_vs_ours_2e4": int(small)},
        "settings": {
            "k": K, "features": "20 waypoints x (x, y), normalised", "seed": seed,
            "n_init": 1, "init": "k-means++", "max_iter": MAX_ITER, "tol": TOL,
            "size_min": "floor(N / (4K)) for ours and k-means-constrained; none for sklearn",
            "ours": ("fit_constrained_kmeans on all N rows (no sampling), exact constrained "
                     f"assignment every iteration, k-means++ seeded on min(N, {DEFAULT_INIT_SIZE})"
                     " rows, float64, all cores"),
            "sklearn": "KMeans(algorithm='lloyd'), unconstrained, float64, all cores",
            "kmc": ("KMeansConstrained(n_jobs=1), min-cost flow over N x K arcs per iteration "
                    "(its arc costs are rounded Euclidean, not squared, distances)"),
            "cpu_count": os.cpu_count(),
            "timing": "wall clock, one run each, sizes smallest first",
        },
    }


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: print the benchmark as one JSON object on stdout (progress bars on stderr)."""
    parser = argparse.ArgumentParser(prog="fleetdata bench anchors", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help=f"small sizes {QUICK_SIZES} for a smoke test")
    parser.add_argument("--sizes", type=int, nargs="+", help="override the sizes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-kmc", action="store_true", help="skip k-means-constrained")
    parser.add_argument("--json", action="store_true", help="accepted for the CLI; output is JSON")
    parser.add_argument("--progress", action="store_true", help="tqdm bars on stderr")
    args = parser.parse_args(argv)
    sizes = args.sizes or (QUICK_SIZES if args.quick else FULL_SIZES)
    result = run_bench(sizes, seed=args.seed, kmc=not args.no_kmc, progress=args.progress)
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
