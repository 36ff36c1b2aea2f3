"""Per-stage benchmark: each per-source stage inside a build against the same stage alone, in one run.

``run_bench(quick=False) -> dict`` (``fleetdata bench stages --json``), in a temporary folder:

1. makes the inputs, untimed: fleet rosbag2 MCAP segments with 1920x1080 fisheye H.264 (1 minute;
   20 s at 640x360 with ``quick``) and a SCAND-style ROS1 bag of the same length written twice
   with large chunks (8 MiB, as real recorders write: :func:`rechunk_ros1_bag`), once plain and
   once LZ4-compressed;
2. two one-worker LocalClusters, started as a build starts its own
   (:func:`fleetdata.dags.runner.local_cluster`): ``build`` with the build's worker environment,
   its tasks in a process the worker spawns (:mod:`fleetdata.dags.task_process`), and
   ``dask_worker`` as ``dask worker`` starts one: dask's own nanny environment and a daemonic
   process, so the tasks run in the worker's thread, for the before/after of the worker settings.
   A first build on each counts only as ``first_use_s`` (what a fresh worker pays once: its excess
   over the warm builds' median);
3. then rounds (below), each: a build into a new folder on each cluster (summed task seconds
   per stage); ``alone``, every task of each per-source stage (ingest, video, labels, samples,
   preferences, report_parts) called one after another on a fresh copy of the build without its
   markers: the stage's function and nothing else (no cluster, no marker, no hashing of its
   outputs); and ``wrapper``, the same tasks through :func:`fleetdata.dags.tasks.execute` (the
   function plus what the build adds around it: the done check, hashing every artefact, the
   marker), on such a copy too. Each runs in a warm standalone process of its own with no dask
   in it, as ``fleetdata ingest`` runs a stage: not in this one, whose threads serve both clusters'
   schedulers and clients (measured: the same tasks ran 2-25 % slower here than in a worker). Each
   has this process's environment (not the variables the clusters' nannies set) and the build
   worker's hash seed (:func:`_standalone`), so the sides differ in where they run and nothing else.

Before each side is timed, ``os.sync()`` writes what the last side and this one's copy left
dirty, so the kernel's writeback of one side's files is not charged to the next. Every side gets
the same number of samples, taken in turns, so a slow moment of a shared machine costs a round,
not a side. A pass meets the machine its predecessor left, so the rounds take the sides in the
orders of a strongly balanced cycle (:func:`side_orders`): each round starts with the side the
last one ended with, and in every eight rounds each side runs right after each side, itself
included, twice. (The balanced Latin square this replaced balanced the pairs within its rows
only: its rows' boundaries ran alone after the wrapper in half its passes, and the build after
the dask_worker build in half of its own; over two runs alone read samples 14 % faster after the
wrapper than after either build.)

After the :data:`ROUNDS` full rounds come :data:`PARTIAL_ROUNDS` (three whole cycles) that re-run
every measured stage but video (:data:`RERUN`): each build starts from a copy of the first build
without those stages' markers and stops after the last of them (``--until``), so the worker
re-runs their tasks and the reductions between them and finds the video done, and the report,
which a partial build would spend over half its time on, is left out; the standalone sides run
the same tasks. A ratio is the median over the rounds that ran the stage of that round's ratio
(the two sides measured seconds to minutes apart), and ``ci90`` gives its 90 % bootstrap interval
over the rounds (:func:`median_ci90`): how far another run on this machine may read.

Each ratio also comes as ``<stage>_<ratio>_cpu``, the same over the CPU time of the thread that ran
the tasks (``TaskResult.cpu_seconds``, ``time.thread_time`` where they ran): a wall ratio above
its CPU ratio is time spent waiting (for the GIL, the cores, the disk), not work.

Reports per stage ``<stage>_build_vs_alone`` = build task-s / alone s (the goal is <= 1.1),
``<stage>_dask_worker_build_vs_alone`` and ``<stage>_wrapper_vs_alone``, the seconds of each side, and
each side's environment variables (``environ``: malloc, thread pools, hash seed) as read in its own
process, so a ratio can be traced to its cause; and ``client_cpu_ms_per_task``, per cluster, the CPU
this process (the build's client, and its cluster's scheduler) spent over a partial build per task
the cluster ran: what dask's messages cost beside the tasks, which on a machine with few cores lands
inside them.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TypeAlias

import dask
import numpy as np
from distributed import Client, LocalCluster
from rosbags.interfaces import ConnectionExtRosbag1
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer

from fleetdata.bench.e2e import fleet_spec, stage_seconds
from fleetdata.dags.fingerprints import content_hashes, fingerprint_sources
from fleetdata.dags.graph import PRODUCTS, GraphBuilder
from fleetdata.dags.runner import (
    SLOW_WORKER_VARIABLES,
    THREAD_VARIABLES,
    local_cluster,
    run_build,
    spawn_environ,
    worker_settings,
)
from fleetdata.dags.runner import log as runner_log
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.dags.task_process import TaskProcesses, in_task_process, task_process_kind
from fleetdata.dags.tasks import Task, TaskResult, execute
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.schemas import layout
from fleetdata.storage.store import Store

STAGES = ("ingest", "video", "labels", "samples", "preferences", "report_parts")
# Stages a partial round re-runs: all but video, which takes four fifths of a build. They take
# 0.1-1.5 s a build here, where one sample scatters by a quarter, so they need many more samples.
RERUN = tuple(s for s in STAGES if s != "video")
CHUNK_BYTES = 8 << 20  # a recorder's chunk: rosbag record's default is 768 KiB, large bags use more
GOAL = 1.1
ROUNDS = 3  # full rounds of every side (2 with quick); video's ratios come from these alone
# Then rounds re-running only RERUN (4 with quick); ratios are medians over all. The small stages'
# tasks take 10-150 ms and their per-round ratios scatter by a quarter, so they need many.
PARTIAL_ROUNDS = 24  # three cycles of side_orders(4)
SIDES = ("build", "dask_worker", "alone", "wrapper")
BOOTSTRAP_RESAMPLES = 2000


def side_orders(n: int) -> list[list[int]]:
    """A strongly balanced cycle of ``2 * n`` rounds of ``n`` sides, as rows of side indices, for
    rounds taken one after another, the last row followed by the first again: each row starts with
    the side the row before ended with, so over the cycle each side runs right after each side,
    itself included, exactly twice (twice after each other side within rows, twice after itself
    across rows), and each side is in each position twice. The first row is 0..n-1; the rest is
    the lexicographically first such cycle (a depth-first search: instant for the benchmark's
    four sides). A balanced Latin square would leave each row's first side without a balanced
    predecessor: taken in a cycle, its rows' boundaries add pairs of their own. Raises
    ValueError where no such cycle exists (``n`` = 1 has none)."""
    rows = [tuple(range(n))]
    pairs = {(a, b): 0 for a in range(n) for b in range(n) if a != b}
    places = {(i, x): 0 for i in range(n) for x in range(n)}

    def count(row: tuple[int, ...], step: int) -> None:
        for a, b in zip(row, row[1:]):
            pairs[a, b] += step
        for i, x in enumerate(row):
            places[i, x] += step

    def fits(row: tuple[int, ...]) -> bool:
        return all(pairs[a, b] < 2 for a, b in zip(row, row[1:])) and all(places[i, x] < 2 for i, x in enumerate(row))

    def extend() -> bool:
        if len(rows) == 2 * n:
            return rows[-1][-1] == rows[0][0]
        for row in itertools.permutations(range(n)):
            if row[0] == rows[-1][-1] and fits(row):
                count(row, 1)
                rows.append(row)
                if extend():
                    return True
                rows.pop()
                count(row, -1)
        return False

    if n < 2:
        raise ValueError(f"a strongly balanced cycle needs at least two sides, not {n}")
    count(rows[0], 1)
    if not extend():
        raise ValueError(f"no strongly balanced cycle of {2 * n} rounds of {n} sides")
    return [list(row) for row in rows]


def median_ci90(values: list[float], seed: int = 0) -> tuple[float, float]:
    """The 5th and 95th percentiles of the median of ``values`` resampled with replacement
    (:data:`BOOTSTRAP_RESAMPLES` times, from ``seed``: the same values give the same interval)."""
    samples = np.random.default_rng(seed).choice(np.asarray(values, float), (BOOTSTRAP_RESAMPLES, len(values)))
    lo, hi = np.percentile(np.median(samples, axis=1), [5, 95])
    return float(lo), float(hi)


def rechunk_ros1_bag(path: Path, chunk_bytes: int = CHUNK_BYTES, compression: str | None = None) -> int:
    """Rewrite the ROS1 bag at ``path`` in place with chunks of about ``chunk_bytes``
    (uncompressed) compressed with ``compression`` ("lz4", "bz2" or None), same connections and
    messages in the same order; returns its chunk count."""
    tmp = path.with_name(f".{path.name}.rechunk")
    tmp.unlink(missing_ok=True)
    with Ros1Reader(path) as reader:
        writer = Ros1Writer(tmp)
        writer.chunk_threshold = chunk_bytes
        if compression is not None:
            writer.set_compression(Ros1Writer.CompressionFormat[compression.upper()])
        with writer:
            out = {}
            for c in reader.connections:
                assert isinstance(c.ext, ConnectionExtRosbag1)  # a ROS 1 bag's connections
                out[c.id] = writer.add_connection(
                    c.topic,
                    c.msgtype,
                    msgdef=c.msgdef.data,
                    md5sum=c.digest,
                    callerid=c.ext.callerid,
                    latching=c.ext.latching,
                )
            for conn, t_ns, raw in reader.messages():
                writer.write(out[conn.id], t_ns, raw)
    tmp.replace(path)
    with Ros1Reader(path) as reader:
        return len(reader.chunk_infos)


def _spec(data: Path, path: Path) -> Path:
    """A spec of the fleet segments and the SCAND Jackal bags (the demo spec's sources for them)."""
    jackal = {
        "dataset": "scand_jackal",
        "root": str(data),
        "glob": "scand/jackal_*.bag",
        "robot_instance": "jackal-01",
        "calibration": "calibration/{robot_instance}.json",
    }
    return fleet_spec(data, path, "bench-stages", (jackal,))


def build_tasks(spec_path: Path, build: Path, results: list[TaskResult]) -> dict[str, list[Task]]:
    """The tasks of every stage of ``spec_path``'s product, in product order, as the runner made them
    for the build at ``build`` whose ``results`` are given (same keys: same sources, fingerprints and
    results)."""
    spec = load_spec(spec_path)
    assert spec.registry is not None  # load_spec always builds one
    product = PRODUCTS[spec.params.get("product", "pretrain")]
    refs = resolve_sources(spec)
    fingerprints, _ = fingerprint_sources(
        refs, spec.registry, Store(build), lambda batches: [content_hashes(b) for b in batches]
    )
    builder = GraphBuilder(product, refs, fingerprints, spec.params, spec.registry, spec.name)
    by_key = {r.key: r for r in results}
    tasks = {name: builder.tasks_for(name, by_key) for name in product.stages}
    missing = [t.label for ts in tasks.values() for t in ts if t.key not in by_key]
    if missing:
        raise RuntimeError(f"the benchmark's tasks differ from its build's: {missing[:3]}")
    return tasks


def _upstream(task: Task, by_key: dict[str, TaskResult]) -> list[TaskResult]:
    return [by_key[k] for k in task.deps + task.unkeyed_deps]


Seconds: TypeAlias = tuple[dict[str, float], dict[str, float]]  # (wall, thread CPU) seconds per stage


def _timed(tasks: dict[str, list[Task]], run: Callable[[Task], None]) -> Seconds:
    """Seconds of ``run`` over each stage's tasks in this thread, stage after stage."""
    wall, cpu = {}, {}
    for name in STAGES:
        start, cpu_start = time.perf_counter(), time.thread_time()
        for task in tasks.get(name, []):
            run(task)
        wall[name], cpu[name] = time.perf_counter() - start, time.thread_time() - cpu_start
    return wall, cpu


def _alone_s(tasks: dict[str, list[Task]], by_key: dict[str, TaskResult], root: Path) -> Seconds:
    """Seconds of each stage's functions called directly on ``root``, stage after stage."""

    def run(task: Task) -> None:
        task.fn(root, *task.args, upstream=_upstream(task, by_key), **task.params)

    return _timed(tasks, run)


def _wrapper_s(tasks: dict[str, list[Task]], by_key: dict[str, TaskResult], root: Path) -> Seconds:
    """Seconds of each stage's tasks through :func:`execute` in this process on ``root`` (a
    build without markers, so every task runs)."""

    def run(task: Task) -> None:
        reads = [by_key[k] for k in task.reads if k in by_key]
        result = execute(task, str(root), _upstream(task, by_key), reads)
        if not result.ok:
            raise RuntimeError(f"{task.stage} [{task.label}] failed in this process: {result.error}")

    return _timed(tasks, run)


# The standalone sides, each in a process of its own (:func:`_standalone`), and the pass each times.
STANDALONE: dict[str, Callable[[dict[str, list[Task]], dict[str, TaskResult], Path], Seconds]] = {
    "alone": _alone_s,
    "wrapper": _wrapper_s,
}


def _build(spec: Path, out: Path, scheduler: str, until: str | None = None) -> tuple[Seconds, list[TaskResult], float]:
    """(summed task seconds per stage, wall and thread CPU; the task results; the CPU seconds of
    this process, the build's client and here its scheduler too, per task the cluster ran) of a
    build of ``spec`` into ``out`` on ``scheduler``, up to stage ``until`` (None: all)."""
    client_start = time.process_time()
    report = run_build(spec, out, scheduler=scheduler, progress=False, until=until)
    client_s = time.process_time() - client_start
    if report.failed:
        raise RuntimeError(f"the benchmark build failed: {report.failed[0].stage}: {report.failed[0].error}")
    cpu: dict[str, float] = {}
    for r in report.results:
        cpu[r.stage] = cpu.get(r.stage, 0.0) + r.cpu_seconds
    ran = sum(not r.skipped for r in report.results)
    return (stage_seconds(report.results)[0], cpu), report.results, client_s / max(1, ran)


def _inputs(data: Path, minutes: float, size: tuple[int, int]) -> dict:
    """Generate the benchmark's logs under ``data``; what they are."""
    generate(
        SampleDataConfig(out=data, minutes=minutes, width=size[0], height=size[1], datasets=("fleet", "scand")),
        progress=False,
    )
    for bag in (data / "scand").glob("*.bag"):
        if bag.name != "jackal_000.bag":
            bag.unlink()
    plain, lz4 = data / "scand" / "jackal_000.bag", data / "scand" / "jackal_001.bag"
    shutil.copyfile(plain, lz4)
    return {
        "fleet_logs": len(list((data / "fleet").glob("*/*"))),
        "size": list(size),
        "video_minutes": minutes,
        "ros1_bags": {
            plain.name: {"compression": "none", "chunks": rechunk_ros1_bag(plain)},
            lz4.name: {"compression": "lz4", "chunks": rechunk_ros1_bag(lz4, compression="lz4")},
        },
        "ros1_chunk_bytes": CHUNK_BYTES,
        "mb": {
            "ros1_bags": round(sum(b.stat().st_size for b in (plain, lz4)) / 1e6, 1),
            "fleet_mcap": round(sum(p.stat().st_size for p in (data / "fleet").rglob("*.mcap")) / 1e6, 1),
        },
    }


@contextmanager
def _quiet(logger: logging.Logger) -> Iterator[None]:
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


def _without_markers(build: Path, stages: tuple[str, ...]) -> Callable[[str, list[str]], list[str]]:
    """A :func:`shutil.copytree` ``ignore`` that leaves out the task markers of ``stages`` in ``build``."""
    markers = build / layout.TASKS_DIR

    def ignore(folder: str, names: list[str]) -> list[str]:
        return [n for n in names if n in stages] if Path(folder) == markers else []

    return ignore


def _fresh_copy(build: Path, root: Path) -> None:
    """``root`` becomes a copy of ``build`` without any stage's markers (what was there goes), for a
    standalone pass to run every task on."""
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(build, root, ignore=_without_markers(build, STAGES))


def _round_ratios(runs: dict[str, list[dict[str, float]]], side: str) -> dict[str, list[float]]:
    """Per stage: ``side``'s seconds over ``alone``'s in each round that ran it."""
    return {k: [r[k] / a[k] for r, a in zip(runs[side], runs["alone"], strict=True) if a.get(k)] for k in STAGES}


ENVIRON = (*SLOW_WORKER_VARIABLES, *THREAD_VARIABLES, "PYTHONHASHSEED")  # what each side's JSON shows


def _worker_side(cluster: LocalCluster) -> tuple[dict[str, str | None], str]:
    """Where the one worker of ``cluster`` runs a build's tasks: the values of :data:`ENVIRON`
    there, and :func:`task_process_kind`."""
    with Client(cluster) as client:
        client.register_plugin(TaskProcesses())
        (kind,) = client.run(task_process_kind).values()
        return client.submit(in_task_process, worker_settings, ENVIRON, pure=False).result(), kind


def _environs(
    clusters: dict[str, LocalCluster], standalone: dict[str, ProcessPoolExecutor]
) -> tuple[dict[str, dict[str, str]], dict[str, str]]:
    """Each side's values of :data:`ENVIRON`, read in its own process (set ones only): where the
    worker of each cluster runs tasks, and each standalone side's process; and each cluster's
    :func:`task_process_kind`."""
    sides = {side: _worker_side(cluster) for side, cluster in clusters.items()}
    out = {side: env for side, (env, _) in sides.items()}
    out.update({side: process.submit(worker_settings, ENVIRON).result() for side, process in standalone.items()})
    environs = {side: {k: v for k, v in env.items() if v is not None} for side, env in out.items()}
    return environs, {side: kind for side, (_, kind) in sides.items()}


@contextmanager
def _standalone(cluster: LocalCluster) -> Iterator[dict[str, ProcessPoolExecutor]]:
    """Per standalone side (:data:`STANDALONE`), a process without dask, started now with the hash
    seed of ``cluster``'s worker, to run that side in: as the build's task process runs no other
    side, no side's process has just run another's passes. (With one process for both, alone read
    0.085-0.088 s of samples after the wrapper and 0.097-0.101 s after a build; with one each, it
    still read 0.077-0.086 s after the wrapper and 0.101-0.117 s after a build: what a pass meets is
    the machine its predecessor left, hence the balanced orders.) Each seed lays out dicts and sets
    its own way: four processes alike but for a random seed ran the same tasks persistently apart
    here (ingest 0.90-1.09 of their median, preferences 0.93-1.09, 10 rounds), and within 0.95-1.05
    (the small stages within 0.98-1.03) with one seed, so a worker and a standalone process with two
    seeds differ by a draw."""
    seed = {"PYTHONHASHSEED": _worker_side(cluster)[0]["PYTHONHASHSEED"]}
    with ExitStack() as stack:
        processes = {}
        for side in STANDALONE:
            processes[side] = stack.enter_context(
                ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
            )
            with spawn_environ(seed):
                processes[side].submit(int).result()  # starts its process here, with that seed
        yield processes


def _rounded(seconds: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 3) for k, v in seconds.items()}


def run_bench(quick: bool = False) -> dict:
    """Run the benchmark (see the module docstring); one JSON-serialisable dict."""
    minutes, size = (0.34, (640, 360)) if quick else (1.0, (1920, 1080))
    full, partial = (2, 4) if quick else (ROUNDS, PARTIAL_ROUNDS)
    dask_environ: dict[str, str | None] = {
        k: str(v) for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()
    }
    runs: dict[str, list[dict[str, float]]] = {side: [] for side in SIDES}
    cpu_runs: dict[str, list[dict[str, float]]] = {side: [] for side in SIDES}  # thread CPU seconds
    client_cpu_per_task: dict[str, list[float]] = {side: [] for side in ("build", "dask_worker")}
    with tempfile.TemporaryDirectory(prefix="fleetdata-bench-stages-") as tmp_name:
        tmp = Path(tmp_name)
        data = _inputs(tmp / "data", minutes, size)
        spec = _spec(tmp / "data", tmp / "spec.yaml")
        # The dask_worker side runs with MALLOC_TRIM_THRESHOLD_, in threads, on purpose: no warnings per build.
        with (
            _quiet(runner_log),
            local_cluster(1) as ours,
            local_cluster(1, environ=dask_environ, daemon=True) as theirs,
            _standalone(ours) as standalone,
        ):
            clusters = {"build": ours.scheduler_address, "dask_worker": theirs.scheduler_address}
            environs, task_processes = _environs({"build": ours, "dask_worker": theirs}, standalone)
            cold = {side: _build(spec, tmp / f"{side}-cold", address) for side, address in clusters.items()}
            built = tmp / "build-cold"
            results = cold["build"][1]
            tasks = build_tasks(spec, built, results)
            by_key = {r.key: r for r in results}
            alone_root = tmp / "alone"  # the standalone sides' copy of the build
            first_pass = {}  # each standalone process's first pass: untimed, as the clusters' first builds
            for side, pass_s in STANDALONE.items():
                _fresh_copy(built, alone_root)
                first_pass[side] = standalone[side].submit(pass_s, tasks, by_key, alone_root).result()[0]
            partial_tasks = {k: v for k, v in tasks.items() if k != "video"}
            last_rerun = max(RERUN, key=list(tasks).index)  # tasks come in product order
            orders = side_orders(len(SIDES))
            for i in range(full + partial):
                rerun, round_tasks, until = (STAGES, tasks, None) if i < full else (RERUN, partial_tasks, last_rerun)
                for side in (SIDES[j] for j in orders[i % len(orders)]):
                    if side in clusters:
                        out_i = tmp / f"{side}-{i}"
                        if i >= full:  # a partial round: the first build less the markers of RERUN
                            shutil.copytree(built, out_i, ignore=_without_markers(built, RERUN))
                        os.sync()  # the copy's and the last side's writes reach the disk untimed
                        seconds, _, client_cpu = _build(spec, out_i, clusters[side], until)
                        if i >= full:
                            client_cpu_per_task[side].append(client_cpu)
                        shutil.rmtree(out_i)
                    else:  # on a fresh copy, as the builds: alone on one folder rewritten round after round
                        # ran slower than the wrapper on fresh copies, which does more (ingest 0.83)
                        _fresh_copy(built, alone_root)
                        os.sync()
                        seconds = standalone[side].submit(STANDALONE[side], round_tasks, by_key, alone_root).result()
                    runs[side].append({k: seconds[0][k] for k in rerun})
                    cpu_runs[side].append({k: seconds[1][k] for k in rerun})
    median = {side: {k: _median([r[k] for r in runs[side] if k in r]) for k in STAGES} for side in SIDES}
    out: dict = {}
    ci90: dict[str, list[float]] = {}
    for prefix, side in (
        ("build_vs_alone", "build"),
        ("dask_worker_build_vs_alone", "dask_worker"),
        ("wrapper_vs_alone", "wrapper"),
    ):
        for k, ratios in _round_ratios(runs, side).items():
            out[f"{k}_{prefix}"] = round(_median(ratios), 3) if ratios else None
            if ratios:
                ci90[f"{k}_{prefix}"] = [round(x, 3) for x in median_ci90(ratios)]
        for k, ratios in _round_ratios(cpu_runs, side).items():
            out[f"{k}_{prefix}_cpu"] = round(_median(ratios), 3) if ratios else None
    worst = [out[f"{n}_build_vs_alone"] for n in STAGES if out[f"{n}_build_vs_alone"] is not None]
    out.update(
        {
            "goal": {"build_vs_alone_max": GOAL, "met": bool(worst) and max(worst) <= GOAL},
            "ci90": ci90,
            "rounds": {
                "full": full,
                "partial": partial,
                "partial_reruns": list(RERUN),
                "partial_until": last_rerun,
                "side_orders": [[SIDES[j] for j in row] for row in orders],
            },
            "median_s": {side: _rounded(median[side]) for side in SIDES},
            "runs_s": {side: [_rounded(r) for r in runs[side]] for side in SIDES},
            "cpu_runs_s": {side: [_rounded(r) for r in cpu_runs[side]] for side in SIDES},
            "first_use_s": {
                **{
                    side: _rounded({k: cold[side][0][0].get(k, 0.0) - median[side][k] for k in STAGES})
                    for side in clusters
                },
                **{
                    side: _rounded({k: first[k] - median[side][k] for k in STAGES})
                    for side, first in first_pass.items()
                },
            },
            "client_cpu_ms_per_task": {
                side: round(_median(v) * 1e3, 3) for side, v in client_cpu_per_task.items() if v
            },
            "environ": environs,
            "task_process": task_processes,
            "data": data,
            "notes": {
                "build": "run_build on a one-worker LocalCluster started as builds start it (warm: a first build "
                "on it came before); summed task seconds per stage",
                "dask_worker": "the same on a one-worker LocalCluster started as `dask worker` starts one: dask's "
                "own nanny environment, a daemonic process, so tasks run in the worker's thread",
                "alone": "each stage's function on a copy of the build, in stage order, in a warm standalone process "
                "without dask",
                "wrapper": "dags.tasks.execute (done check, artefact hashing, marker) so, in a standalone process of "
                "its own",
                "ratios": f"median of the round's side/alone over the {full} full rounds and, for every stage but "
                f"video, the {partial} partial ones (builds up to {last_rerun}); each round runs every side once, "
                "in the orders of rounds.side_orders, in turn; ci90: the median's 90 % bootstrap interval",
                "client_cpu": "CPU of this process (the build's client and its cluster's scheduler) over a "
                "partial build, per task the cluster ran: median over the partial rounds",
                "first_use": "the first build's (or standalone pass's) stage seconds less the warm median: what a "
                "fresh worker or process pays once",
            },
            "cpu_count": os.cpu_count() or 1,
            "load_avg_1min": round(os.getloadavg()[0], 2),
        }
    )
    return out
