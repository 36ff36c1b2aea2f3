"""Benchmark: the planner, scheduler and manifest at SideWalks-300's 48,508 segments.

``run_bench(segments=48_508, quick=False) -> dict`` (``fleetdata bench scale --json``), in a
temporary folder:

1. writes ``segments`` tiny source files (64 bytes each) under 281 robot folders, untimed;
2. builds them twice with :func:`fleetdata.dags.runner.run_product`: the pretrain product's real
   graph (every stage, its dependencies, keys, batches, markers, manifest and pruning) whose stage
   functions are metadata-only (each task writes one small JSON artefact), on a LocalCluster with
   one worker per core. The first build hashes every source and runs every task; the second is a
   no-op rebuild (stat cache, every task verified by signature and skipped).

3. times the build's serial reductions on synthetic inputs of that size
   (:mod:`fleetdata.bench.scale_reductions`): ``reductions`` maps each reduction stage to its
   seconds (what ``bench plan`` takes), ``reduction_details`` says what each one read.

Each build runs in its own process, so each one's peak memory is its own. Per build: seconds of
source discovery, cluster start, fingerprinting, graph construction, submission, running, the
manifest (writing it and pruning), the total, and ``plan_submit_manifest_s`` (everything but
running the tasks and starting the cluster: what the issue's 120 s goal covers); peak RSS of the
client process (which hosts the LocalCluster's scheduler) and of the largest worker; task and
batch counts; and the goals checked (``goals``: plan + submit + manifest under 120 s and 4 GB,
no-op rebuild under 60 s). ``seconds_per_task``: the first build's running time per task over
the workers, the scheduler overhead ``bench plan`` uses.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from functools import partial
from multiprocessing import get_context
from pathlib import Path

from fleetdata.bench.scale_reductions import run_reductions
from fleetdata.dags.graph import PRODUCTS, STAGES, StageDef
from fleetdata.dags.runner import run_product
from fleetdata.dags.spec import BuildSpec, SourceSpec, resolve_sources
from fleetdata.dags.tasks import Artefact, TaskOutput, TaskResult
from fleetdata.schemas import layout
from fleetdata.schemas.registry import packaged_registry
from fleetdata.storage.atomic import write_json_atomic

SEGMENTS = 48_508
ROBOTS = 281
QUICK_SEGMENTS = 2_000
GOAL_PLAN_S, GOAL_PLAN_GB, GOAL_NOOP_S = 120.0, 4.0, 60.0
GOAL_REDUCTION_S = 60.0  # each reduction that stays one task, at SideWalks-300 size
# bench scale_reductions' names -> the reduction stages they time (what bench plan reads).
REDUCTION_STAGES = {"shards_index_merge": "shards", "quarantine_merge": "quarantine", "report_merge": "report"}


def _write_sources(root: Path, segments: int) -> None:
    for i in range(segments):
        folder = root / f"robot_{i % ROBOTS:03d}"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"seg_{i:06d}.bin").write_bytes(i.to_bytes(8, "little") * 8)


def _per_source_task(root: Path, ref, registry, *, upstream: list[TaskResult], stage: str, **_) -> TaskOutput:
    """One small artefact per source and stage, naming its inputs (a stand-in for real work)."""
    rel = f"scale/{stage}/{layout.source_slug(ref.dataset, ref.source)}.json"
    write_json_atomic({"source": ref.source, "upstream": [u.key for u in upstream]}, root / rel)
    return TaskOutput([Artefact(rel, "json")], {"episodes_table": rel, "labelled": [], "quarantine": None})


def _reduction_task(root: Path, registry, *, upstream: list[TaskResult], stage: str, **_) -> TaskOutput:
    rel = f"scale/{stage}.json"
    write_json_atomic({"upstream": len(upstream), "ok": sum(u.ok for u in upstream)}, root / rel)
    return TaskOutput([Artefact(rel, "json")], {"scales": {}, "anchors_sha256": None, "scales_m": {}})


def _group_task(root: Path, group: int, refs, registry, *, upstream: list[TaskResult], stage: str, **_) -> TaskOutput:
    rel = f"scale/{stage}/{layout.group_name(group)}.json"
    write_json_atomic({"group": group, "sources": len(refs), "upstream": len(upstream)}, root / rel)
    return TaskOutput([Artefact(rel, "json")], {"group": group, "splits": {}, "quarantine": None})


def metadata_only_stages() -> dict:
    """The pipeline's stage definitions with metadata-only functions (same graph, same keys)."""

    def stand_in(s: StageDef) -> Callable[..., TaskOutput]:
        return _per_source_task if s.per_source else _group_task if s.group_count else _reduction_task

    return {name: replace(s, fn=partial(stand_in(s), stage=name)) for name, s in STAGES.items()}


def _build(sources: str, out: str) -> dict:
    """One build in this (fresh) process: its timings, counts and peak memory."""
    spec = BuildSpec(
        "bench-scale",
        (SourceSpec("fleet", Path(sources), "robot_*/seg_*.bin", "{parent}", None),),
        {},
        None,
        packaged_registry(),
    )
    start = time.perf_counter()
    refs = resolve_sources(spec)
    discover_s = time.perf_counter() - start
    report = run_product(spec, PRODUCTS["pretrain"], refs, out, progress=False, stages=metadata_only_stages())
    total_s = time.perf_counter() - start
    if report.failed:
        raise RuntimeError(f"bench scale: {report.failed[0].stage} failed: {report.failed[0].error}")
    t = report.timings
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    plan_s = discover_s + t["fingerprint_s"] + t["graph_s"] + t["submit_s"] + t["manifest_s"]
    return {
        "discover_s": round(discover_s, 2),
        **{k: t[k] for k in ("cluster_s", "fingerprint_s", "graph_s", "submit_s", "run_s", "manifest_s")},
        "total_s": round(total_s, 2),
        "plan_submit_manifest_s": round(plan_s, 2),
        "peak_rss_client_gb": round(self_kb / 2**20, 3),
        "peak_rss_worker_gb": round(child_kb / 2**20, 3),
        "tasks": len(report.results),
        "skipped": sum(r.skipped for r in report.results),
        "batch_size": t["batch_size"],
        "sources": t["sources"],
    }


def _in_fresh_process(sources: Path, out: Path) -> dict:
    # spawn: a clean interpreter per build (its own peak memory); not daemonic, so its
    # LocalCluster can start worker processes.
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(_build, str(sources), str(out)).result()


def run_bench(segments: int = SEGMENTS, quick: bool = False, progress: bool = False) -> dict:
    """Run the benchmark (see the module docstring); returns one JSON-serialisable dict."""
    if quick:
        segments = min(segments, QUICK_SEGMENTS)
    with tempfile.TemporaryDirectory(prefix="fleetdata-bench-scale-") as tmp_name:
        tmp = Path(tmp_name)
        _write_sources(tmp / "logs", segments)
        if progress:
            print(f"bench scale: {segments} sources written; first build", file=sys.stderr)
        first = _in_fresh_process(tmp / "logs", tmp / "build")
        if progress:
            print("bench scale: no-op rebuild", file=sys.stderr)
        noop = _in_fresh_process(tmp / "logs", tmp / "build")
        manifest_mb = (tmp / "build" / layout.MANIFEST).stat().st_size / 2**20
    if progress:
        print("bench scale: the reductions on synthetic inputs", file=sys.stderr)
    details = run_reductions(segments)
    workers = os.cpu_count() or 1
    return {
        "segments": segments,
        "first_build": first,
        "noop_rebuild": noop,
        "seconds_per_task": round(first["run_s"] * workers / max(1, first["tasks"]), 6),
        "manifest_mb": round(manifest_mb, 1),
        "reductions": {stage: details[name]["seconds"] for name, stage in REDUCTION_STAGES.items() if name in details},
        "reduction_details": details,
        "goals": {
            "plan_submit_manifest_s": [first["plan_submit_manifest_s"], GOAL_PLAN_S],
            "peak_rss_client_gb": [first["peak_rss_client_gb"], GOAL_PLAN_GB],
            "noop_rebuild_s": [noop["total_s"], GOAL_NOOP_S],
            "serial_reduction_s": [max(d["seconds"] for d in details.values()), GOAL_REDUCTION_S],
            "met": first["plan_submit_manifest_s"] < GOAL_PLAN_S
            and first["peak_rss_client_gb"] < GOAL_PLAN_GB
            and noop["total_s"] < GOAL_NOOP_S
            and all(d["seconds"] < GOAL_REDUCTION_S for d in details.values()),
        },
        "notes": {
            "tasks": "the pretrain product's graph with metadata-only stage functions (one JSON artefact each)",
            "plan_submit_manifest_s": "discovery + fingerprinting + graph + submission + manifest and pruning; "
            "not the cluster start or the tasks' running",
            "noop_rebuild_s": "the whole second build, cluster start included",
        },
        "cpu_count": workers,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
