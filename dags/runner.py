"""Run a build spec's stage graph on dask.distributed.

``run_build`` fingerprints every source (content hashes, in parallel), expands the product's graph
into content-keyed tasks, submits them with their dependencies to a dask cluster (a LocalCluster
sized to the machine, or an existing scheduler by address), shows a progress bar per stage, and
finally writes ``BUILD/manifest.json``, all under the build folder's lock (:mod:`fleetdata.dags.lock`): a
second build into the same folder fails at once, naming the first one's pid. Completed tasks are
skipped after verifying their checksums; a SIGKILLed build re-runs only what had not
completed; failed tasks are reported with their input and their dependants are not run, while
reductions go on with what succeeded.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import dask
from distributed import Client, LocalCluster, as_completed
from tqdm import tqdm

from fleetdata.dags.graph import PRODUCTS, STAGES, GraphBuilder
from fleetdata.dags.lock import BuildLock
from fleetdata.dags.manifest import prune_stale, write_manifest
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.dags.stages import source_fingerprint
from fleetdata.dags.tasks import TaskResult, execute
from fleetdata.schemas import layout

# How long to try reaching a ``--scheduler`` before giving up: an address nobody answers at
# fails in seconds, not after distributed's default of half a minute of retries.
CONNECT_TIMEOUT_S = 5


class BuildArgumentError(ValueError):
    """An argument of :func:`run_build` is out of range (a usage error, not a build failure)."""


class SchedulerUnreachable(RuntimeError):
    """No dask scheduler answered at the given address."""


@dataclass(frozen=True)
class BuildReport:
    results: list[TaskResult]
    manifest_path: Path
    dashboard: str | None

    @property
    def failed(self) -> list[TaskResult]:
        return [r for r in self.results if not r.ok]

    def counts(self) -> dict[str, Counter]:
        out: dict[str, Counter] = {}
        for r in self.results:
            out.setdefault(r.stage, Counter())["skipped" if r.skipped else "ran" if r.ok else "failed"] += 1
        return out


def remove_partial_files(root: Path) -> int:
    """Delete temporary files an interrupted run left behind (``.<name>.<pid>.tmp``)."""
    n = 0
    for p in root.rglob(".*.tmp"):
        if p.is_file():
            p.unlink()
            n += 1
    return n


def _client(scheduler: str | None, workers: int | None, processes: bool) -> tuple[Client, LocalCluster | None]:
    if scheduler:
        try:
            return Client(scheduler, timeout=CONNECT_TIMEOUT_S), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise SchedulerUnreachable(
                f"cannot reach the dask scheduler at {scheduler} within {CONNECT_TIMEOUT_S} s: {exc}"
            ) from exc
    n = workers or os.cpu_count() or 1
    # Every ready task goes to a worker at once (no root-task queuing), so the workers, not the
    # scheduler's queue, order ready tasks by priority: see the stage priorities in dags.graph.
    with dask.config.set({"distributed.scheduler.worker-saturation": float("inf")}):
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=1, processes=processes, dashboard_address=None, silence_logs=40
        )
    return Client(cluster), cluster


def _collect(futures: dict, results: dict[str, TaskResult], bars: dict, keys: list[str] | None = None) -> None:
    """Wait for the tasks ``keys`` (None: every submitted task) and record their results."""
    pending = [f for k, f in futures.items() if k not in results and (keys is None or k in keys)]
    for fut in as_completed(pending):
        r: TaskResult = fut.result()
        results[r.key] = r
        bars[r.stage].update(1)


def run_build(
    spec_path: Path,
    out: Path,
    scheduler: str | None = None,
    workers: int | None = None,
    product: str | None = None,
    progress: bool = True,
    processes: bool = True,
    until: str | None = None,
) -> BuildReport:
    """Build ``spec_path`` into ``out``; ``until``: stop after that stage (and what it needs);
    ``processes=False`` runs the LocalCluster's workers as threads of this process (for debugging).
    Raises :class:`BuildArgumentError` for ``workers`` < 1 or an ``until`` the product lacks,
    :class:`SchedulerUnreachable` when nobody answers at ``scheduler``."""
    if workers is not None and workers < 1:
        raise BuildArgumentError(f"--workers must be at least 1, got {workers}")
    spec = load_spec(spec_path)
    prod = PRODUCTS[product or spec.params.get("product", "pretrain")]
    if until is not None:
        if until not in prod.stages:
            raise BuildArgumentError(
                f"--until: stage {until!r} is not in product {prod.name!r} ({', '.join(prod.stages)})"
            )
        prod = replace(prod, stages=prod.stages[: prod.stages.index(until) + 1])
    refs = resolve_sources(spec)
    with BuildLock(out):
        return _run_locked(spec, prod, refs, out, scheduler, workers, progress, processes)


def _run_locked(
    spec, prod, refs, out: Path, scheduler: str | None, workers: int | None, progress: bool, processes: bool
) -> BuildReport:
    """The build, with ``out``'s lock held: no other build's temporary files can be live there."""
    remove_partial_files(out)
    client, cluster = _client(scheduler, workers, processes)
    dashboard = client.dashboard_link if scheduler else None
    try:
        fingerprints = client.gather(client.map(source_fingerprint, refs, registry=spec.registry, pure=False))
        builder = GraphBuilder(prod, refs, fingerprints, spec.params, spec.registry, spec.name)
        futures: dict = {}
        results: dict[str, TaskResult] = {}
        tasks = []
        bars = {}
        for depth, name in enumerate(prod.stages):
            used = STAGES[name].uses
            if used is not None:
                # This stage's keys depend on that reduction's result: wait for it (only it).
                _collect(futures, results, bars, [t.key for t in builder.by_stage[used]])
            stage_tasks = builder.tasks_for(name, results)
            tasks += stage_tasks
            bars[name] = tqdm(total=len(stage_tasks), desc=f"{name:>14s}", unit="task", disable=not progress)
            priority = depth if STAGES[name].priority is None else STAGES[name].priority
            for task in stage_tasks:
                upstream = [futures[d] for d in task.deps + task.unkeyed_deps]
                futures[task.key] = client.submit(
                    execute, task, str(out), upstream, priority=priority, key=f"{task.stage}-{task.key}", pure=False
                )
        _collect(futures, results, bars)
        for bar in bars.values():
            bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    ordered = [results[t.key] for t in tasks]
    manifest = write_manifest(out, spec, prod, refs, fingerprints, tasks, ordered)
    prune_stale(out, manifest)
    return BuildReport(ordered, out / layout.MANIFEST, dashboard)


def format_report(report: BuildReport) -> str:
    """Per-stage counts and seconds, then every failure with its input."""
    lines = [f"{'stage':>14s} {'ran':>5s} {'skipped':>7s} {'failed':>6s} {'task-s':>8s}"]
    secs: dict[str, float] = {}
    for r in report.results:
        secs[r.stage] = secs.get(r.stage, 0.0) + r.seconds
    for stage, c in report.counts().items():
        lines.append(f"{stage:>14s} {c['ran']:5d} {c['skipped']:7d} {c['failed']:6d} {secs[stage]:8.1f}")
    for r in report.failed:
        lines.append(f"FAILED {r.stage} [{r.label}]: {r.error}")
    return "\n".join(lines)
