"""Per-stage benchmark: each per-source stage inside a build against the same stage alone, in one run.

``run_bench(quick=False) -> dict`` (``fleetdata bench stages --json``), in a temporary folder:

1. makes the inputs, untimed: fleet rosbag2 MCAP segments with 1920x1080 fisheye H.264 (1 minute;
   20 s at 640x360 with ``quick``) and a SCAND-style ROS1 bag of the same length written twice
   with large chunks (8 MiB, as real recorders write: :func:`rechunk_ros1_bag`), once plain and
   once LZ4-compressed;
2. ``build``: three builds into new folders on one one-worker LocalCluster started as a build
   starts its own (:func:`fleetdata.dags.runner.local_cluster`); per stage the faster of the
   second and third one's summed task seconds counts (the worker has imported what the stages
   use), the first one's excess over it is ``first_use_s``, what a fresh worker pays once;
3. ``dask_env``: the same on a LocalCluster started with dask's own nanny environment (what
   ``dask worker`` gives), for the before/after of the worker settings;
4. ``alone``: every task of each per-source stage (ingest, video, labels, samples, preferences,
   report_parts) called in this process, one after another, on a copy of the build: the stage's
   function and nothing else (no cluster, no marker, no hashing of its outputs);
5. ``wrapper``: the same tasks through :func:`fleetdata.dags.tasks.execute` in this process (the
   function plus what the build adds around it: the done check, hashing every artefact, the
   marker), on a fresh copy with no markers. Steps 4 and 5 take turns three times and the fastest
   pass of each counts per stage (as the build's side does: the same rule for both).

Reports per stage ``<stage>_build_vs_alone`` = build task-s / alone s (the goal is <= 1.1),
``<stage>_dask_env_build_vs_alone`` and ``<stage>_wrapper_vs_alone``, the seconds of each side, and
both worker environments, so a ratio can be traced to its cause.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import dask
from rosbags.interfaces import ConnectionExtRosbag1
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer

from fleetdata.bench.e2e import fleet_spec, stage_seconds
from fleetdata.dags.fingerprints import content_hashes, fingerprint_sources
from fleetdata.dags.graph import PRODUCTS, GraphBuilder
from fleetdata.dags.runner import local_cluster, run_build, worker_environ
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.dags.tasks import Task, TaskResult, execute
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.schemas import layout
from fleetdata.storage.store import Store

STAGES = ("ingest", "video", "labels", "samples", "preferences", "report_parts")
CHUNK_BYTES = 8 << 20  # a recorder's chunk: rosbag record's default is 768 KiB, large bags use more
GOAL = 1.1
ROUNDS = 3  # in-process passes of each side; the fastest counts
WARM_BUILDS = 2  # builds on a warm worker per environment; the fastest counts per stage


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
    """The tasks of every stage of ``spec_path``'s product, as the runner made them for the build
    at ``build`` whose ``results`` are given (same keys: same sources, fingerprints and results)."""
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


def _alone_s(tasks: dict[str, list[Task]], by_key: dict[str, TaskResult], root: Path) -> dict[str, float]:
    """Seconds of each stage's functions called directly on ``root``, stage after stage."""
    out = {}
    for name in STAGES:
        start = time.perf_counter()
        for task in tasks.get(name, []):
            task.fn(root, *task.args, upstream=_upstream(task, by_key), **task.params)
        out[name] = time.perf_counter() - start
    return out


def _wrapper_s(tasks: dict[str, list[Task]], by_key: dict[str, TaskResult], root: Path) -> dict[str, float]:
    """Seconds of each stage's tasks through :func:`execute` in this process on ``root`` (a
    build without markers, so every task runs)."""
    out = {}
    for name in STAGES:
        start = time.perf_counter()
        for task in tasks.get(name, []):
            reads = [by_key[k] for k in task.reads if k in by_key]
            result = execute(task, str(root), _upstream(task, by_key), reads)
            if not result.ok:
                raise RuntimeError(f"{name} [{task.label}] failed in this process: {result.error}")
        out[name] = time.perf_counter() - start
    return out


def _build(spec: Path, out: Path, scheduler: str) -> tuple[dict[str, float], list[TaskResult]]:
    """(summed task seconds per stage, the task results) of a build of ``spec`` into ``out`` on
    ``scheduler``."""
    report = run_build(spec, out, scheduler=scheduler, progress=False)
    if report.failed:
        raise RuntimeError(f"the benchmark build failed: {report.failed[0].stage}: {report.failed[0].error}")
    return stage_seconds(report.results)[0], report.results


def _cold_and_warm(spec: Path, tmp: Path, name: str, environ: dict | None) -> tuple[dict, dict, list[TaskResult]]:
    """(cold, warm) stage seconds and the first warm build's results: builds into new folders
    ``<name>-cold``, ``<name>-warm<i>`` on one one-worker LocalCluster started with ``environ``
    (None: the build's own): the first on a fresh worker process, then :data:`WARM_BUILDS` more,
    the fastest of which counts per stage."""
    with local_cluster(1, environ=environ) as cluster:
        cold, _ = _build(spec, tmp / f"{name}-cold", cluster.scheduler_address)
        warm = [_build(spec, tmp / f"{name}-warm{i}", cluster.scheduler_address) for i in range(WARM_BUILDS)]
    return cold, {k: min(w[0].get(k, 0.0) for w in warm) for k in STAGES}, warm[0][1]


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


def _ratios(num: dict[str, float], den: dict[str, float]) -> dict[str, float | None]:
    return {k: round(num.get(k, 0.0) / den[k], 3) if den[k] else None for k in STAGES}


def run_bench(quick: bool = False) -> dict:
    """Run the benchmark (see the module docstring); one JSON-serialisable dict."""
    minutes, size = (0.34, (640, 360)) if quick else (1.0, (1920, 1080))
    dask_environ = {k: str(v) for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()}
    with tempfile.TemporaryDirectory(prefix="fleetdata-bench-stages-") as tmp_name:
        tmp = Path(tmp_name)
        data = _inputs(tmp / "data", minutes, size)
        spec = _spec(tmp / "data", tmp / "spec.yaml")
        cold, warm, results = _cold_and_warm(spec, tmp, "build", None)
        dask_cold, dask_warm, _ = _cold_and_warm(spec, tmp, "dask-env", dask_environ)
        built = tmp / "build-warm0"
        tasks = build_tasks(spec, built, results)
        by_key = {r.key: r for r in results}
        alone_root, wrapper_root = tmp / "alone", tmp / "wrapper"
        shutil.copytree(built, alone_root)
        markers = layout.TASK_MARKER.split("/")[0]
        alone_runs, wrapper_runs = [], []
        for _ in range(ROUNDS):  # taking turns: a slow moment of the machine costs both sides
            alone_runs.append(_alone_s(tasks, by_key, alone_root))
            shutil.rmtree(wrapper_root, ignore_errors=True)
            shutil.copytree(built, wrapper_root, ignore=shutil.ignore_patterns(markers))
            wrapper_runs.append(_wrapper_s(tasks, by_key, wrapper_root))
    alone = {k: min(run[k] for run in alone_runs) for k in STAGES}
    wrapper = {k: min(run[k] for run in wrapper_runs) for k in STAGES}
    out: dict = {}
    for prefix, ratios in (
        ("build_vs_alone", _ratios(warm, alone)),
        ("dask_env_build_vs_alone", _ratios(dask_warm, alone)),
        ("wrapper_vs_alone", _ratios(wrapper, alone)),
    ):
        out.update({f"{k}_{prefix}": v for k, v in ratios.items()})
    worst = [out[f"{n}_build_vs_alone"] for n in STAGES if out[f"{n}_build_vs_alone"] is not None]
    out.update(
        {
            "goal": {"build_vs_alone_max": GOAL, "met": bool(worst) and max(worst) <= GOAL},
            "alone_s": {k: round(v, 3) for k, v in alone.items()},
            "alone_runs_s": [{k: round(v, 3) for k, v in run.items()} for run in alone_runs],
            "wrapper_runs_s": [{k: round(v, 3) for k, v in run.items()} for run in wrapper_runs],
            "wrapper_s": {k: round(v, 3) for k, v in wrapper.items()},
            "build_task_s": {k: round(warm.get(k, 0.0), 3) for k in STAGES},
            "dask_env_build_task_s": {k: round(dask_warm.get(k, 0.0), 3) for k in STAGES},
            "first_use_s": {k: round(cold.get(k, 0.0) - warm.get(k, 0.0), 3) for k in STAGES},
            "dask_env_first_use_s": {k: round(dask_cold.get(k, 0.0) - dask_warm.get(k, 0.0), 3) for k in STAGES},
            "worker_environ": {k: v for k, v in worker_environ(1).items() if v is not None},
            "dask_environ": dask_environ,
            "data": data,
            "notes": {
                "alone": f"each stage's function on a copy of the build, in this process, in stage order; the "
                f"fastest of {ROUNDS} passes taking turns with the wrapper's",
                "wrapper": f"dags.tasks.execute in this process (done check, artefact hashing, marker); fastest of "
                f"{ROUNDS}",
                "build": f"run_build on a one-worker LocalCluster started as builds start it: per stage the fastest "
                f"of {WARM_BUILDS} builds after the first on that worker (warm: its modules imported); summed "
                "task seconds",
                "dask_env": "the same on a one-worker LocalCluster with dask's own nanny environment",
                "first_use": "the first build's stage seconds less the second's: what a fresh worker pays once",
            },
            "cpu_count": os.cpu_count() or 1,
            "load_avg_1min": round(os.getloadavg()[0], 2),
        }
    )
    return out
