"""Benchmark: our constrained K-means against scikit-learn KMeans and k-means-constrained.

``run_bench(sizes, seed)`` generates synthetic normalised trajectories (``synthetic``), clusters
their 20 x 2 xy features into K=64 with each method and returns one JSON-ready dict:
- ours_s / sklearn_s: N -> seconds (wall clock, best of ``repeats`` alternating runs; every run
  is in ours_runs_s / sklearn_runs_s, process CPU seconds of the best in *_cpu_s);
- kmc_s_2e4: k-means-constrained at the smallest size only (one run: it solves a min-cost flow
  with N x K arcs per iteration and needs minutes at 2e4);
- ours_vs_sklearn_1e6: our time over scikit-learn's at the largest size (also in CPU time);
  kmc_vs_ours_2e4: k-means-constrained's time over ours at the smallest size;
- min_cluster (per method and N) and min_cluster_ok: every run of ours honoured size_min;
- cost (per method and N): the fitted objective, so speed is not bought with quality;
- ours_no_init_refine_s: ours at the largest size without the seed refinement (init_iter=0);
- settings and the machine's load average, since other work on the machine skews wall times.
All methods get the same K, n_init=1, k-means++ seeding, max_iter and tol (scikit-learn's
rule: summed squared centre shift <= tol x mean variance) and all CPU cores; ours and
k-means-constrained the same size_min.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Sequence

import numpy as np

from fleetdata.anchors.kmeans import DEFAULT_INIT_ITER, DEFAULT_INIT_SIZE, default_size_min, fit_constrained_kmeans
from fleetdata.bench.synthetic_trajectories import synthetic_trajectories

K = 64
MAX_ITER = 100
TOL = 1e-4
FULL_SIZES = (20_000, 100_000, 1_000_000)
QUICK_SIZES = (2_000, 5_000, 10_000)


def _features(traj: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(traj[:, :, :2].reshape(traj.shape[0], -1))


def _time(fn: Any) -> tuple[float, float, Any]:
    """(wall seconds, process CPU seconds, result) of fn()."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def _ours(traj: np.ndarray, seed: int, progress: bool, init_iter: int = DEFAULT_INIT_ITER) -> tuple[float, float, dict]:
    wall, cpu, fit = _time(
        lambda: fit_constrained_kmeans(
            traj, K, seed=seed, max_iter=MAX_ITER, tol=TOL, init_iter=init_iter, progress=progress
        )
    )
    return (
        wall,
        cpu,
        {
            "min_cluster": int(fit.sizes.min()),
            "cost": fit.cost,
            "iterations": fit.iterations,
            "ok": bool(fit.sizes.min() >= fit.size_min),
        },
    )


def _sklearn(feats: np.ndarray, seed: int) -> tuple[float, float, dict]:
    from sklearn.cluster import KMeans

    km = KMeans(
        n_clusters=K, init="k-means++", n_init=1, max_iter=MAX_ITER, tol=TOL, algorithm="lloyd", random_state=seed
    )
    wall, cpu, km = _time(lambda: km.fit(feats))
    return (
        wall,
        cpu,
        {
            "min_cluster": int(np.bincount(km.labels_, minlength=K).min()),
            "cost": float(km.inertia_),
            "iterations": int(km.n_iter_),
        },
    )


def _kmc(feats: np.ndarray, seed: int, size_min: int) -> tuple[float, float, dict]:
    from k_means_constrained import KMeansConstrained

    km = KMeansConstrained(
        n_clusters=K,
        size_min=size_min,
        init="k-means++",
        n_init=1,
        max_iter=MAX_ITER,
        tol=TOL,
        random_state=seed,
        n_jobs=1,
    )
    wall, cpu, km = _time(lambda: km.fit(feats))
    labels = km.labels_
    cost = float(((feats - km.cluster_centers_[labels]) ** 2).sum())
    return (
        wall,
        cpu,
        {
            "min_cluster": int(np.bincount(labels, minlength=K).min()),
            "cost": cost,
            "iterations": int(getattr(km, "n_iter_", -1)),
        },
    )


def run_bench(
    sizes: Sequence[int] = FULL_SIZES, seed: int = 0, kmc: bool = True, repeats: int = 1, progress: bool = False
) -> dict:
    """Run every method on every size (k-means-constrained on the smallest only); see module."""
    sizes = sorted(int(n) for n in sizes)
    t_start, load_start = time.perf_counter(), os.getloadavg()
    runs: dict = {"ours": {}, "sklearn": {}}
    cpu: dict = {"ours": {}, "sklearn": {}}
    detail: dict = {"ours": {}, "sklearn": {}, "kmc": {}}
    kmc_wall = kmc_cpu = None
    for n in sizes:
        traj = synthetic_trajectories(n, seed)
        feats = _features(traj)
        key = str(n)
        for method in ("ours", "sklearn"):
            runs[method][key], cpu[method][key] = [], None
        for _ in range(repeats):  # alternate, so a burst of load hits both alike
            for method, fn in (
                ("ours", lambda: _ours(traj, seed, progress)),
                ("sklearn", lambda: _sklearn(feats, seed)),
            ):
                wall, c, d = fn()
                if not runs[method][key] or wall < min(runs[method][key]):
                    cpu[method][key], detail[method][key] = c, d
                runs[method][key].append(wall)
        if kmc and n == sizes[0]:
            kmc_wall, kmc_cpu, detail["kmc"][key] = _kmc(feats, seed, default_size_min(n, K))
    small, large = str(sizes[0]), str(sizes[-1])
    traj = synthetic_trajectories(sizes[-1], seed)
    plain_wall, plain_cpu, plain = _ours(traj, seed, progress, init_iter=0)
    best = {m: {n: min(v) for n, v in r.items()} for m, r in runs.items()}
    return {
        "ours_s": best["ours"],
        "sklearn_s": best["sklearn"],
        "kmc_s_2e4": kmc_wall,
        "ours_vs_sklearn_1e6": best["ours"][large] / best["sklearn"][large],
        "kmc_vs_ours_2e4": None if kmc_wall is None else kmc_wall / best["ours"][small],
        "min_cluster_ok": all(d["ok"] for d in detail["ours"].values()) and plain["ok"],
        "ours_cpu_s": cpu["ours"],
        "sklearn_cpu_s": cpu["sklearn"],
        "kmc_cpu_s_2e4": kmc_cpu,
        "ours_vs_sklearn_cpu_1e6": cpu["ours"][large] / cpu["sklearn"][large],
        "ours_runs_s": runs["ours"],
        "sklearn_runs_s": runs["sklearn"],
        "ours_no_init_refine_s": {large: plain_wall},
        "ours_no_init_refine_cpu_s": {large: plain_cpu},
        "min_cluster": {m: {n: d["min_cluster"] for n, d in v.items()} for m, v in detail.items()},
        "size_min": {str(n): default_size_min(n, K) for n in sizes},
        "cost": {m: {n: d["cost"] for n, d in v.items()} for m, v in detail.items()},
        "iterations": {m: {n: d["iterations"] for n, d in v.items()} for m, v in detail.items()},
        "ratio_sizes": {"ours_vs_sklearn_1e6": int(large), "kmc_vs_ours_2e4": int(small)},
        "load_average": {"start": list(load_start), "end": list(os.getloadavg())},
        "elapsed_s": time.perf_counter() - t_start,
        "settings": {
            "k": K,
            "features": "20 waypoints x (x, y), normalised, float64",
            "seed": seed,
            "n_init": 1,
            "init": "k-means++",
            "max_iter": MAX_ITER,
            "tol": TOL,
            "repeats": repeats,
            "size_min": "floor(N / (4K)) for ours and k-means-constrained; none for sklearn",
            "ours": (
                "fit_constrained_kmeans on all N rows (no sampling), exact constrained "
                "assignment every iteration; k-means++ seeded on min(N, "
                f"{DEFAULT_INIT_SIZE}) rows and, when N is larger, refined there by "
                f"{DEFAULT_INIT_ITER} constrained Lloyd iterations (init_iter) before the "
                "max_iter iterations on all rows"
            ),
            "sklearn": "KMeans(algorithm='lloyd'), unconstrained, k-means++ on all rows",
            "kmc": (
                "KMeansConstrained(n_jobs=1): min-cost flow over N x K arcs per iteration "
                "(its arc costs are rounded Euclidean, not squared, distances)"
            ),
            "cpu_count": os.cpu_count(),
            "timing": "wall clock; sizes smallest first",
        },
    }


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: print the benchmark as one JSON object on stdout (progress bars on stderr)."""
    parser = argparse.ArgumentParser(
        prog="fleetdata bench anchors", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help=f"small sizes {QUICK_SIZES} for a smoke test")
    parser.add_argument("--sizes", type=int, nargs="+", help="override the sizes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-kmc", action="store_true", help="skip k-means-constrained")
    parser.add_argument("--json", action="store_true", help="accepted for the CLI; output is JSON")
    parser.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="runs per method and size (best is reported; the full run with 1 takes about 6 minutes on 2 cores)",
    )
    parser.add_argument("--progress", action="store_true", help="tqdm bars on stderr")
    args = parser.parse_args(argv)
    sizes = args.sizes or (QUICK_SIZES if args.quick else FULL_SIZES)
    result = run_bench(sizes, seed=args.seed, kmc=not args.no_kmc, repeats=args.repeats, progress=args.progress)
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
