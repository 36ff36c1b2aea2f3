"""Benchmark: our constrained K-means against scikit-learn KMeans and k-means-constrained.

``run_bench(sizes, seed)`` generates synthetic normalised trajectories (``synthetic``, float32
like the samples' traj_norm), clusters their 20 x 2 xy features into K=64 with each method and
returns one JSON-ready dict (N as a string key):
- ours_s / sklearn_s: N -> seconds (wall clock, best of ``repeats`` alternating runs; every run
  is in ours_runs_s / sklearn_runs_s, process CPU seconds of the best in *_cpu_s);
- ours_vs_sklearn / ours_vs_sklearn_cpu: N -> our time over scikit-learn's (wall, CPU);
- kmc_s: N -> k-means-constrained's time at the smallest size, run only when that size is at
  most ``KMC_MAX_N`` (it solves a min-cost flow with N x K arcs per iteration: minutes at 2e4,
  hours far above); kmc_skipped says why it did not run (None when it ran); kmc_vs_ours: N ->
  its time over ours;
- peak_rss_gib / start_rss_gib: method -> N -> the process's resident memory at the peak of
  that method's best run and when it started (GiB, sampled from /proc every ``RSS_POLL_S``;
  both include the trajectories, 240 B a sample, that every method is handed);
  max_rss_gib: the process's ru_maxrss at the end;
- min_cluster (per method and N) against size_min (N -> floor(N / (4K))), and min_cluster_ok:
  every run of ours honoured size_min;
- cost (per method and N): the fitted objective, so speed is not bought with quality;
- ours_no_init_refine_s: ours at the largest size without the seed refinement (init_iter=0),
  only when there are several sizes (an ablation, not worth another run at a single size);
- cluster (only with ``cluster=True`` / ``--cluster``, at the smallest size; else None): N ->
  ``cluster_run``: ours on a 2-worker LocalCluster (every block pass a task on the worker
  processes) against ours in this process, wall seconds, their ratio and same_bytes;
- thread_pools: what limiting BLAS to one thread costs per block pass, in this process with the
  pipeline's stages loaded (as a task process has them): ``threadpool_limits`` (which inspects
  every loaded library each call) against ``blocks.one_blas_thread`` (one inspection per process),
  milliseconds a call and their ratio;
- settings and the machine's load average, since other work on the machine skews wall times.
All methods get the same K, n_init=1, k-means++ seeding, max_iter and tol (scikit-learn's
rule: summed squared centre shift <= tol x mean variance), the same values (float32
trajectories; scikit-learn gets them as float64, so that both compute in float64) and the same
threads (``threads``: ours on that many block threads, scikit-learn's OpenMP limited to it);
ours and k-means-constrained the same size_min.

Where our time goes (cProfile, one thread, 1e6 rows, 30 iterations): about two thirds in the
full scans, of which the float64 GEMM ``X @ C.T`` in cache-sized pieces (``blocks._values``) is
~60% and the passes that turn its (K, piece) values into the best cluster, the runner-up bound
and the active rows are the rest; a fifth in the partial rescans that widen a price's radius
(one or two per iteration, distances to the grown clusters only); the sparse solve and the
k-means++ seeding a few per cent each. scikit-learn's Lloyd iteration is the same GEMM plus a
fused argmin, so at equal iterations (both usually stop at max_iter here) ours costs about 1.6
to 2x its CPU time: the price of the exact size constraint (measured on 2 shared cores: 1.8x
CPU at 2e6 and 2e7). In wall time it is 2.2 to 2.5x: scikit-learn's OpenMP loop keeps both
cores busy, while the sparse solve and the merges of the block results run on the main thread
between block passes, so ours averages 1.1 to 1.6 busy cores (less when other jobs hold one).
Computing the GEMM in float32 would halve it but change the results, which are kept bitwise
identical for the same input. Since issue #28 each block keeps its scan state (best cluster,
margins, active rows and their features) where it was scanned and the driver merges only
per-block summaries: no N-sized array is concatenated, copied or counted on the main thread per
pass (at 2e7 that was ~0.7 GB of copies per Lloyd iteration), and float32 rows are widened to
float64 per cache-sized piece instead of per block; the fitted bytes are unchanged.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from fleetdata.anchors.blocks import one_blas_thread
from fleetdata.anchors.kmeans import DEFAULT_INIT_ITER, DEFAULT_INIT_SIZE, default_size_min, fit_constrained_kmeans
from fleetdata.pipeline.sample_data.synthetic_trajectories import synthetic_trajectories

K = 64
MAX_ITER = 100
TOL = 1e-4
FULL_SIZES = (20_000, 100_000, 1_000_000)
QUICK_SIZES = (2_000, 5_000, 10_000)
KMC_MAX_N = 20_000  # k-means-constrained runs only at sizes up to this
CLUSTER_WORKERS = 2  # worker processes of the cluster run (``cluster=True``)
RSS_POLL_S = 0.01  # seconds between resident-memory samples
GIB = 2**30


def threads() -> int:
    """Cores this process may run on: every method gets this many threads."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _rss_bytes() -> int:
    """Resident memory of this process now (Linux /proc; elsewhere the peak so far)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@dataclass(frozen=True)
class Run:
    """One timed run: wall and process CPU seconds, RSS (bytes) at its start and its peak, and
    the method's summary (min_cluster, cost, iterations, ...)."""

    wall: float
    cpu: float
    start_rss: int
    peak_rss: int
    detail: dict


def _measure(fn: Callable[[], dict]) -> Run:
    """Run fn() while a thread samples the RSS; returns the timing and fn's summary."""
    start = _rss_bytes()
    peak = [start]
    done = threading.Event()

    def poll() -> None:
        while not done.wait(RSS_POLL_S):
            peak[0] = max(peak[0], _rss_bytes())

    sampler = threading.Thread(target=poll, daemon=True)
    sampler.start()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        detail = fn()
    finally:
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        done.set()
        sampler.join()
    return Run(wall, cpu, start, max(peak[0], _rss_bytes()), detail)


def _features(traj: np.ndarray) -> np.ndarray:
    """(N, 40) float64 xy features of float trajectories (N, 20, 3)."""
    return np.ascontiguousarray(traj[:, :, :2].reshape(traj.shape[0], -1), dtype=np.float64)


def _ours(traj: np.ndarray, seed: int, n_threads: int, progress: bool, init_iter: int = DEFAULT_INIT_ITER) -> Run:
    def fit() -> dict:
        f = fit_constrained_kmeans(
            traj,
            K,
            seed=seed,
            max_iter=MAX_ITER,
            tol=TOL,
            init_iter=init_iter,
            n_threads=n_threads,
            progress=progress,
        )
        return {
            "min_cluster": int(f.sizes.min()),
            "cost": f.cost,
            "iterations": f.iterations,
            "ok": bool(f.sizes.min() >= f.size_min),
        }

    return _measure(fit)


def _sklearn(traj: np.ndarray, seed: int, n_threads: int) -> Run:
    from sklearn.cluster import KMeans

    def fit() -> dict:
        # A fresh float64 copy per run, centred in place (copy_x=False): scikit-learn's own
        # copy would double its memory for nothing. Its time starts after the copy.
        feats = _features(traj)
        km = KMeans(
            n_clusters=K,
            init="k-means++",
            n_init=1,
            max_iter=MAX_ITER,
            tol=TOL,
            algorithm="lloyd",
            random_state=seed,
            copy_x=False,
        )
        t0, c0 = time.perf_counter(), time.process_time()
        with threadpool_limits(limits=n_threads, user_api="openmp"):
            km.fit(feats)
        return {
            "min_cluster": int(np.bincount(km.labels_, minlength=K).min()),
            "cost": float(km.inertia_),
            "iterations": int(km.n_iter_),
            "fit_s": (time.perf_counter() - t0, time.process_time() - c0),
        }

    return _fit_time(_measure(fit))


def _fit_time(run: Run) -> Run:
    """The run with wall and CPU of the fit alone (detail['fit_s']), not the feature copy."""
    wall, cpu = run.detail.pop("fit_s")
    return Run(wall, cpu, run.start_rss, run.peak_rss, run.detail)


def _kmc(traj: np.ndarray, seed: int, size_min: int) -> Run:
    from k_means_constrained import KMeansConstrained

    feats = _features(traj)

    def fit() -> dict:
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
        km.fit(feats)
        labels = km.labels_
        return {
            "min_cluster": int(np.bincount(labels, minlength=K).min()),
            "cost": float(((feats - km.cluster_centers_[labels]) ** 2).sum()),
            "iterations": int(getattr(km, "n_iter_", -1)),
        }

    return _measure(fit)


def cluster_run(traj: np.ndarray, seed: int, workers: int = CLUSTER_WORKERS) -> dict:
    """Ours in this process and on a LocalCluster of ``workers`` single-thread worker
    processes (``fit_constrained_kmeans_cluster``: every block pass a task on the workers),
    side by side: wall seconds of each (the cluster's without starting it or scattering the
    blocks), their ratio, and whether both fits have the same bytes."""
    from distributed import Client, LocalCluster

    from fleetdata.anchors.kmeans import fit_constrained_kmeans_cluster, scatter_blocks

    t0 = time.perf_counter()
    here = fit_constrained_kmeans(traj, K, seed=seed, max_iter=MAX_ITER, tol=TOL)
    here_s = time.perf_counter() - t0
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        with Client(cluster) as client:
            futures, rows = scatter_blocks(client, traj)
            t0 = time.perf_counter()
            there = fit_constrained_kmeans_cluster(
                client, futures, rows, traj.shape[1], K, seed=seed, max_iter=MAX_ITER, tol=TOL
            )
            there_s = time.perf_counter() - t0
    same = all(getattr(here, a).tobytes() == getattr(there, a).tobytes() for a in ("anchors", "labels", "prices"))
    return {
        "workers": workers,
        "in_process_s": here_s,
        "cluster_s": there_s,
        "cluster_vs_in_process": there_s / here_s,
        "same_bytes": bool(same and here.cost == there.cost),
    }


def thread_pool_limits_ms(calls: int = 20) -> dict:
    """Milliseconds a call of each way to give BLAS one thread, alternating, with the pipeline's
    stages imported; see the module docstring."""
    import fleetdata.dags.stages  # noqa: F401 - the libraries a task process has loaded

    def per_call(limit: Callable[[], Any]) -> float:
        start = time.perf_counter()
        with limit():
            pass
        return (time.perf_counter() - start) * 1e3

    with one_blas_thread():  # its one inspection, as the first block pass pays it
        pass
    inspect_each: list[float] = []
    inspect_once: list[float] = []
    for _ in range(calls):
        inspect_each.append(per_call(lambda: threadpool_limits(limits=1, user_api="blas")))
        inspect_once.append(per_call(one_blas_thread))
    each, once = float(np.median(inspect_each)), float(np.median(inspect_once))
    maps = Path("/proc/self/maps").read_text()
    return {
        "threadpool_limits_ms": round(each, 3),
        "one_blas_thread_ms": round(once, 4),
        "threadpool_limits_vs_one_blas_thread": round(each / once, 1),
        "shared_objects": len({line.split()[-1] for line in maps.splitlines() if ".so" in line}),
    }


def kmc_skip_reason(sizes: Sequence[int], kmc: bool) -> str | None:
    """Why k-means-constrained does not run at the smallest size, or None when it does."""
    if not kmc:
        return "disabled (kmc=False / --no-kmc)"
    if min(sizes) > KMC_MAX_N:
        return f"smallest size {min(sizes)} > {KMC_MAX_N}: its N x K-arc min-cost flow would take hours"
    return None


def _best_runs(
    traj: np.ndarray, seed: int, n_threads: int, repeats: int, progress: bool
) -> tuple[dict[str, Run], dict[str, list[float]]]:
    """Best run (least wall time) of ours and of scikit-learn, and every run's wall time."""
    best: dict[str, Run] = {}
    walls: dict[str, list[float]] = {"ours": [], "sklearn": []}
    for _ in range(repeats):  # alternate, so a burst of load hits both alike
        for method, fn in (
            ("ours", lambda: _ours(traj, seed, n_threads, progress)),
            ("sklearn", lambda: _sklearn(traj, seed, n_threads)),
        ):
            run = fn()
            walls[method].append(run.wall)
            if method not in best or run.wall < best[method].wall:
                best[method] = run
    return best, walls


def _per_size(runs: dict[str, dict[str, Run]], field: Callable[[Run], Any]) -> dict:
    """method -> N -> field(run)."""
    return {m: {n: field(r) for n, r in per_n.items()} for m, per_n in runs.items()}


def _ratio(a: dict[str, Run], b: dict[str, Run], field: str) -> dict[str, float]:
    return {n: getattr(a[n], field) / getattr(b[n], field) for n in a if n in b}


def run_bench(
    sizes: Sequence[int] = FULL_SIZES,
    seed: int = 0,
    kmc: bool = True,
    repeats: int = 1,
    progress: bool = False,
    cluster: bool = False,
) -> dict:
    """Run every method on every size (k-means-constrained on the smallest only); see module.
    cluster: also ``cluster_run`` at the smallest size (result field ``cluster``, else None)."""
    sizes = sorted(int(n) for n in sizes)
    t_start, load_start = time.perf_counter(), os.getloadavg()
    n_threads = threads()
    runs: dict[str, dict[str, Run]] = {"ours": {}, "sklearn": {}, "kmc": {}}
    walls: dict[str, dict[str, list[float]]] = {"ours": {}, "sklearn": {}}
    kmc_skipped = kmc_skip_reason(sizes, kmc)
    plain, cluster_result = None, None
    for n in sizes:
        key = str(n)
        traj = synthetic_trajectories(n, seed, dtype=np.float32)
        best, per_run = _best_runs(traj, seed, n_threads, repeats, progress)
        for method in best:
            runs[method][key], walls[method][key] = best[method], per_run[method]
        if kmc_skipped is None and n == sizes[0]:
            runs["kmc"][key] = _kmc(traj, seed, default_size_min(n, K))
        if len(sizes) > 1 and n == sizes[-1]:
            plain = _ours(traj, seed, n_threads, progress, init_iter=0)
        if cluster and n == sizes[0]:
            cluster_result = {str(n): cluster_run(traj, seed)}
        del traj  # the next size's trajectories must not sit beside these
    ours_runs = [*runs["ours"].values(), *([plain] if plain else [])]
    return {
        "ours_s": _per_size(runs, lambda r: r.wall)["ours"],
        "sklearn_s": _per_size(runs, lambda r: r.wall)["sklearn"],
        "kmc_s": _per_size(runs, lambda r: r.wall)["kmc"],
        "kmc_skipped": kmc_skipped,
        "ours_vs_sklearn": _ratio(runs["ours"], runs["sklearn"], "wall"),
        "ours_vs_sklearn_cpu": _ratio(runs["ours"], runs["sklearn"], "cpu"),
        "kmc_vs_ours": _ratio(runs["kmc"], runs["ours"], "wall"),
        "min_cluster_ok": all(r.detail["ok"] for r in ours_runs),
        "ours_cpu_s": _per_size(runs, lambda r: r.cpu)["ours"],
        "sklearn_cpu_s": _per_size(runs, lambda r: r.cpu)["sklearn"],
        "kmc_cpu_s": _per_size(runs, lambda r: r.cpu)["kmc"],
        "ours_runs_s": walls["ours"],
        "sklearn_runs_s": walls["sklearn"],
        "ours_no_init_refine_s": None if plain is None else {str(sizes[-1]): plain.wall},
        "ours_no_init_refine_cpu_s": None if plain is None else {str(sizes[-1]): plain.cpu},
        "peak_rss_gib": _per_size(runs, lambda r: r.peak_rss / GIB),
        "start_rss_gib": _per_size(runs, lambda r: r.start_rss / GIB),
        "max_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB,
        "min_cluster": _per_size(runs, lambda r: r.detail["min_cluster"]),
        "size_min": {str(n): default_size_min(n, K) for n in sizes},
        "cost": _per_size(runs, lambda r: r.detail["cost"]),
        "iterations": _per_size(runs, lambda r: r.detail["iterations"]),
        "cluster": cluster_result,
        "thread_pools": thread_pool_limits_ms(),
        "load_average": {"start": list(load_start), "end": list(os.getloadavg())},
        "elapsed_s": time.perf_counter() - t_start,
        "settings": {
            "k": K,
            "features": "20 waypoints x (x, y), normalised; float32 data, float64 arithmetic",
            "seed": seed,
            "n_init": 1,
            "init": "k-means++",
            "max_iter": MAX_ITER,
            "tol": TOL,
            "repeats": repeats,
            "threads": n_threads,
            "size_min": "floor(N / (4K)) for ours and k-means-constrained; none for sklearn",
            "ours": (
                "fit_constrained_kmeans on all N rows (no sampling), exact constrained "
                "assignment every iteration; k-means++ seeded on min(N, "
                f"{DEFAULT_INIT_SIZE}) rows and, when N is larger, refined there by "
                f"{DEFAULT_INIT_ITER} constrained Lloyd iterations (init_iter) before the "
                "max_iter iterations on all rows; features kept float32, computed on in "
                "float64 blocks"
            ),
            "sklearn": (
                "KMeans(algorithm='lloyd', copy_x=False), unconstrained, k-means++ on all rows, "
                "float64 features (timed without building them), OpenMP limited to threads"
            ),
            "kmc": (
                "KMeansConstrained(n_jobs=1): min-cost flow over N x K arcs per iteration "
                f"(its arc costs are rounded Euclidean, not squared, distances); only at N <= {KMC_MAX_N}"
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
    parser.add_argument(
        "--cluster",
        action="store_true",
        help=f"also ours on a {CLUSTER_WORKERS}-worker LocalCluster vs in process, at the smallest size",
    )
    args = parser.parse_args(argv)
    sizes = args.sizes or (QUICK_SIZES if args.quick else FULL_SIZES)
    result = run_bench(
        sizes, seed=args.seed, kmc=not args.no_kmc, repeats=args.repeats, progress=args.progress, cluster=args.cluster
    )
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
