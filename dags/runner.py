"""Run a build spec's stage graph on dask.distributed.

``run_build`` fingerprints every source (content hashes, in parallel, re-hashing only sources
whose stat signature changed: :mod:`fleetdata.dags.fingerprints`), expands the product's graph into
content-keyed tasks, submits them with their dependencies to a dask cluster (a LocalCluster sized
to the machine, or an existing scheduler by address) in batches of sources per stage, shows one
progress bar line on a terminal, and finally writes ``BUILD/manifest.json``, all under the build's lock
(:mod:`fleetdata.dags.lock`): a second build into the same build fails at once, naming the first
one. The build may be a local folder or an object-store URL (workers then need no shared disk). Completed tasks are
skipped after verifying their checksums; a SIGKILLed build re-runs only what had not
completed; failed tasks are reported with their input and their dependants are not run, while
reductions go on with what succeeded.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import dask
import pyarrow as pa
import pyarrow.parquet as pq
from dask.typing import Key
from distributed import Client, Future, LocalCluster, as_completed
from tqdm import tqdm

from fleetdata.dags.fingerprints import content_hashes, fingerprint_sources
from fleetdata.dags.graph import PRODUCTS, STAGES, GraphBuilder, Product, StageDef
from fleetdata.dags.lock import build_lock
from fleetdata.dags.manifest import prune_stale, write_manifest
from fleetdata.dags.spec import BuildSpec, SpecError, check_output, load_spec, resolve_sources
from fleetdata.dags.summary import BuildSummary, summarize
from fleetdata.dags.task_process import (
    TaskProcesses,
    execute_batch_in_process,
    pickled_tasks,
    task_process_kind,
    thread_workers_warning,
)
from fleetdata.dags.tasks import STORAGE_FAILURE, Task, TaskResult, done_result
from fleetdata.schemas import layout
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.store import Store, storage_failure

# How long to try reaching a ``--scheduler`` before giving up: an address nobody answers at
# fails in seconds, not after distributed's default of half a minute of retries.
CONNECT_TIMEOUT_S = 5
# Sources per cluster task at most (see batch_size): small enough that a batch of video tasks
# still spreads over a cluster, large enough that dask's ~1 ms per task stays small.
MAX_BATCH = 64
# Batches per message to the scheduler at most: a stage's batches go in as few messages as that
# allows, each sent as soon as it is made, so the workers start while the rest is pickled, and
# none is a graph of hundreds of MB (64 tasks a batch pickle to about 0.4 MB).
MESSAGE_BATCHES = 16


# Warnings about the cluster (a worker setting known to slow tasks): on stderr when nothing else
# handles them (logging's last-resort handler prints the bare message).
log = logging.getLogger(__name__)


class BuildArgumentError(ValueError):
    """An argument of :func:`run_build` is out of range (a usage error, not a build failure)."""


class SchedulerUnreachable(RuntimeError):
    """No dask scheduler answered at the given address."""


class BuildStorageError(RuntimeError):
    """The build's own storage failed (disk full, read-only, object store unreachable or without
    its bucket): the build stopped with no manifest written; a rerun keeps every done task."""


_RERUN = "nothing half-written is visible; fix it and rerun: done tasks are kept"


@dataclass(frozen=True)
class BuildReport:
    results: list[TaskResult]
    manifest_path: str  # a local path or URL
    dashboard: str | None
    # Seconds per phase (fingerprint, graph, submit, run, manifest) and source hashing counts.
    timings: dict = field(default_factory=dict)
    summary: BuildSummary = BuildSummary()  # what the build lost (dags.summary)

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


# dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in every worker. Setting any glibc malloc
# threshold turns its dynamic mmap threshold off, so every buffer over 128 KiB (a bag chunk read,
# a decoded image) is mapped, zero-filled and unmapped anew: `bench stages` measured ingest tasks
# at 2.2x their time alone with it, 1.6x without. Workers get glibc's defaults, as a stage alone has.
SLOW_WORKER_VARIABLES = ("MALLOC_TRIM_THRESHOLD_",)
# Thread pools (BLAS, OpenMP) sized to the worker's share of the cores, as dask does for one per core.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def worker_environ(n_workers: int, cores: int | None = None) -> dict[str, str | None]:
    """The ``distributed.nanny.pre-spawn-environ`` the build's LocalCluster of ``n_workers`` starts
    its workers with on ``cores`` cores (default: this machine's): dask's own entries, less
    :data:`SLOW_WORKER_VARIABLES` (None: unset), and each thread pool sized to cores // workers."""
    threads = str(max(1, (cores or os.cpu_count() or 1) // max(1, n_workers)))
    env = {k: None if v is None else str(v) for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()}
    env.update({k: None for k in SLOW_WORKER_VARIABLES})
    env.update({k: threads for k in THREAD_VARIABLES})
    return env


def slow_worker_settings(environs: dict[str, dict[str, str]]) -> list[str]:
    """One line per worker setting known to slow tasks, given each worker's environment (by
    address; only :data:`SLOW_WORKER_VARIABLES` need be present), naming the workers and the fix."""
    lines = []
    for var in SLOW_WORKER_VARIABLES:
        slow = sorted(addr for addr, env in environs.items() if env.get(var) is not None)
        if slow:
            lines.append(
                f"{len(slow)} of {len(environs)} dask worker(s) run with {var}={environs[slow[0]][var]} "
                f"(e.g. {slow[0]}): glibc then maps every buffer over 128 KiB anew, which can make tasks several "
                f"times slower; start the workers with `distributed.nanny.pre-spawn-environ.{var}: null` in their "
                f"dask config (see the README's cluster recipe)"
            )
    return lines


def worker_settings(names: tuple[str, ...] = SLOW_WORKER_VARIABLES) -> dict[str, str | None]:
    """This process's values of the environment variables ``names`` (None: unset); run on each
    worker to check it."""
    return {k: os.environ.get(k) for k in names}


@contextmanager
def spawn_environ(env: Mapping[str, str | None]) -> Iterator[None]:
    """Inside the block, this process's environment has ``env``'s variables set (None: removed),
    for the processes it starts there to inherit; after it, the environment is as before, whatever
    the block set. dask's nanny copies its pre-spawn variables into the environment of the process
    that starts it, workers inherit that environment, and an entry the config unsets only goes
    unset: so an earlier cluster's (or the shell's) MALLOC_TRIM_THRESHOLD_ reached our workers,
    and dask's reached every process this one started afterwards."""
    saved = dict(os.environ)
    for k, v in env.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    try:
        yield
    finally:
        for k in set(os.environ) - set(saved):
            del os.environ[k]
        os.environ.update({k: v for k, v in saved.items() if os.environ.get(k) != v})


def _client(scheduler: str | None, workers: int | None, processes: bool) -> tuple[Client, LocalCluster | None]:
    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SchedulerUnreachable(
                f"cannot reach the dask scheduler at {scheduler} within {CONNECT_TIMEOUT_S} s: {exc}"
            ) from exc
        client.register_plugin(TaskProcesses())
        warning = thread_workers_warning(client.run(task_process_kind))
        for line in [*slow_worker_settings(client.run(worker_settings)), *([warning] if warning else [])]:
            log.warning(line)
        return client, None
    cluster = local_cluster(workers or os.cpu_count() or 1, processes)
    client = Client(cluster)
    client.register_plugin(TaskProcesses(processes))  # threads of this process (to debug) run tasks in themselves
    return client, cluster


def local_cluster(
    n_workers: int, processes: bool = True, environ: dict[str, str | None] | None = None, daemon: bool = False
) -> LocalCluster:
    """The LocalCluster a build starts: ``n_workers`` single-threaded workers (processes that may
    start processes of their own, unless ``daemon``, or threads of this process), started with
    ``environ`` (default :func:`worker_environ`); this process's environment is left as it was
    (:func:`spawn_environ`)."""
    # Every ready task goes to a worker at once (no root-task queuing), so the workers, not the
    # scheduler's queue, order ready tasks by priority: see the stage priorities in dags.graph.
    env = worker_environ(n_workers) if environ is None else environ
    config = {
        "distributed.scheduler.worker-saturation": float("inf"),
        "distributed.nanny.pre-spawn-environ": env,
        "distributed.worker.daemon": daemon,  # False: a worker may start its task processes (dags.task_process)
    }
    # Only the unset entries: a variable the shell sets still wins over the config, as in dask.
    with dask.config.set(config), spawn_environ({k: None for k, v in env.items() if v is None}):
        return LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=processes,
            dashboard_address=None,
            # No dashboard, and its HTTP endpoints (health, metrics) on a free port rather than
            # 8787, which a second build or any other dask on the machine may hold.
            scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"},
            silence_logs=40,
        )


def batch_size(n_sources: int, n_workers: int) -> int:
    """Sources per cluster task of a per-source stage: one each for small builds; enough that
    every worker still gets about eight batches per stage, at most :data:`MAX_BATCH`."""
    return max(1, min(MAX_BATCH, n_sources // (8 * max(1, n_workers))))


def run_build(
    spec_path: Path,
    out: str | Path,
    scheduler: str | None = None,
    workers: int | None = None,
    product: str | None = None,
    progress: bool = True,
    processes: bool = True,
    until: str | None = None,
    rehash: bool = False,
    root: str | Path | None = None,
) -> BuildReport:
    """Build ``spec_path`` into ``out`` (a folder or a URL: see :mod:`fleetdata.storage.store`);
    ``until``: stop after that stage (and what it needs); ``processes=False`` runs the
    LocalCluster's workers as threads of this process (for debugging); ``rehash``: read every
    source and every done task's artefacts again instead of trusting unchanged signatures;
    ``root``: every source's root instead of the spec's. Raises :class:`BuildArgumentError` for
    ``workers`` < 1 or an ``until`` the product lacks, :class:`SchedulerUnreachable` when nobody
    answers at ``scheduler``."""
    if workers is not None and workers < 1:
        raise BuildArgumentError(f"--workers must be at least 1, got {workers}")
    spec = load_spec(spec_path, root)
    prod = PRODUCTS[product or spec.params.get("product", "pretrain")]
    if until is not None:
        if until not in prod.stages:
            raise BuildArgumentError(
                f"--until: stage {until!r} is not in product {prod.name!r} ({', '.join(prod.stages)})"
            )
        prod = replace(prod, stages=prod.stages[: prod.stages.index(until) + 1])
    check_output(spec, out)
    start = time.perf_counter()
    refs = resolve_sources(spec)
    if not refs:
        roots = ", ".join(sorted({str(s.root) for s in spec.sources}))
        raise SpecError(f"{spec_path}: the spec's globs match no logs under {roots}")
    discover_s = time.perf_counter() - start
    report = run_product(spec, prod, refs, out, scheduler, workers, progress, processes, rehash)
    report.timings["discover_s"] = round(discover_s, 3)
    return report


def run_product(
    spec: BuildSpec,
    prod: Product,
    refs: list[SourceRef],
    out: str | Path,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    processes: bool = True,
    rehash: bool = False,
    stages: dict[str, StageDef] = STAGES,
) -> BuildReport:
    """:func:`run_build` of ``refs`` for a resolved spec and product, under the build's lock;
    ``stages``: the stage definitions the product names (the pipeline's by default)."""
    store = Store(out)
    try:
        with build_lock(store):
            return _run_locked(spec, prod, refs, store, scheduler, workers, progress, processes, rehash, stages)
    except Exception as exc:
        # Releasing the lock on a store that is gone fails too: the first storage error counts.
        chain = [exc, *_causes(exc)]
        stopped = next((e for e in reversed(chain) if isinstance(e, BuildStorageError)), None)
        if stopped is not None:
            raise stopped from None
        what = storage_failure(exc)
        if what is None:
            raise
        raise BuildStorageError(f"{store.url}: the build stopped: {what}; {_RERUN}") from exc


def _causes(exc: BaseException) -> list[BaseException]:
    out: list[BaseException] = []
    cause = exc.__cause__ or exc.__context__
    while cause is not None and cause not in out:
        out.append(cause)
        cause = cause.__cause__ or cause.__context__
    return out


def _run_locked(
    spec, prod, refs, store: Store, scheduler, workers, progress: bool, processes: bool, rehash: bool, stages
) -> BuildReport:
    """The build, with its lock held: no other build's temporary files can be live there."""
    if store.local is not None:
        remove_partial_files(store.local)
    timings: dict = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = round(now - clock, 3)
        clock = now

    client, cluster = _client(scheduler, workers, processes)
    dashboard = client.dashboard_link if scheduler else None
    try:
        n_workers = max(1, sum(client.nthreads().values()))
        lap("cluster_s")

        def hash_many(batches):
            return client.gather(client.map(content_hashes, batches, pure=False))

        fingerprints, timings["sources"] = fingerprint_sources(refs, spec.registry, store, hash_many, rehash)
        lap("fingerprint_s")
        builder = GraphBuilder(prod, refs, fingerprints, spec.params, spec.registry, spec.name, stages)
        size = batch_size(len(builder.sources), n_workers)
        timings["batch_size"] = size
        run = _Submission(client, store, rehash, progress)
        tasks = []
        graph_s = submit_s = 0.0
        for depth, name in enumerate(prod.stages):
            used = stages[name].uses
            if used is not None:
                # This stage's keys depend on that reduction's result: wait for it (only it).
                run.wait([t.key for t in builder.by_stage[used]])
            t0 = time.perf_counter()
            stage_tasks = builder.tasks_for(name, run.results)
            t1 = time.perf_counter()
            tasks += stage_tasks
            priority = depth if stages[name].priority is None else stages[name].priority
            groups = [stage_tasks[i : i + size] for i in range(0, len(stage_tasks), size)]
            run.submit(name, groups if stages[name].per_source else [stage_tasks], priority)
            # The tasks and results so far live until the build ends: out of the cyclic GC's
            # passes, which otherwise walk them all again and again (a fifth of a no-op rebuild
            # at 48,508 segments). Unfrozen below, so they are collected as usual after.
            gc.freeze()
            graph_s, submit_s = graph_s + t1 - t0, submit_s + time.perf_counter() - t1
        run.wait(None)
        lap("run_s")
        # run_s: from the first submission to the last result, less building and submitting.
        timings.update(graph_s=round(graph_s, 3), submit_s=round(submit_s, 3))
        timings["run_s"] = round(timings["run_s"] - graph_s - submit_s, 3)
    finally:
        gc.unfreeze()
        client.close()
        if cluster is not None:
            cluster.close()
    ordered = [run.results[t.key] for t in tasks]
    broken = next((r for r in ordered if not r.ok and r.error.startswith(STORAGE_FAILURE)), None)
    if broken is not None:  # no manifest: the build is not done, and the next run resumes it
        what = broken.error[len(STORAGE_FAILURE) :]
        if store.local is not None:
            remove_partial_files(store.local)  # a failed writer's temporary files (the lock is ours)
        raise BuildStorageError(f"{store.url}: the build stopped: {what} ({broken.stage} [{broken.label}]); {_RERUN}")
    clock = time.perf_counter()
    manifest = write_manifest(store, spec, prod, refs, fingerprints, tasks, ordered)
    prune_stale(store, manifest)
    lap("manifest_s")
    datasets = sorted({ref.dataset for ref, _ in builder.sources})
    summary = summarize(_merged(store, ordered, "episodes"), _merged(store, ordered, "quarantine"), datasets)
    return BuildReport(ordered, store.url_of(layout.MANIFEST), dashboard, timings, summary)


def _merged(store: Store, results: list[TaskResult], stage: str) -> pa.Table | None:
    """The table the reduction ``stage`` (episodes or quarantine) merged, with only the columns the
    summary reads (a few MB at SideWalks-300 size); None when the stage did not run, failed or
    wrote no such table (the metadata-only stand-ins of ``bench scale``)."""
    rel, columns = {
        "episodes": (layout.EPISODES, ["dataset", "split"]),
        "quarantine": (layout.QUARANTINE, ["reason", "source"]),
    }[stage]
    if not any(a["path"] == rel for r in results if r.stage == stage and r.ok for a in r.artefacts):
        return None
    return pq.read_table(pa.BufferReader(store.read_bytes(rel)), columns=columns)


class _Submission:
    """The batches submitted so far, their results, and one progress bar line. On a local
    disk a task whose inputs are known and done is verified here, not sent to the cluster: a
    no-op rebuild submits nothing.

    A stage's batches go to the scheduler in messages of up to :data:`MESSAGE_BATCHES`
    (``Client.map``), and results come back only when the build needs them: a reduction's, whose
    result the next stage's keys depend on, and the rest at the end, one gather each time. A
    batch's result stays on its worker until then, and a later batch reading it gets it from
    there, so no message carries thousands of results. A message per batch and a gather per result
    cost the client's process (with a LocalCluster's scheduler) and the worker 3-4 ms of CPU a
    batch: on a 2-core machine, dask's CPU inside samples' 20 ms tasks fell from 15 to 3 ms a task
    without them, and ``bench stages``' ``client_cpu_ms_per_task`` from 20 to 12 ms.

    The bar counts every task submitted so far and is named after the first stage, in product
    order, that has tasks left, with its tasks done (``video 3/12``): stages run side by side, so
    a bar per stage would stack a dozen lines. It is drawn only on a terminal (stderr a TTY), never
    into a log file. It counts a batch when it is done, before its result comes back."""

    def __init__(self, client: Client, store: Store, rehash: bool, progress: bool):
        self.client, self.store, self.rehash = client, store, rehash
        self.batch_of: dict[str, Future] = {}  # task key -> the future of the batch running it
        self.pending: dict[Key, _Batch] = {}  # future key -> its batch, until its result is here
        self.results: dict[str, TaskResult] = {}
        self.counts: dict[str, list[int]] = {}  # stage -> [tasks done, tasks], in submission order
        # disable=None: tqdm's own rule, no bar when stderr is not a terminal (a log file, a pipe).
        self.bar = tqdm(total=0, unit="task", disable=None if progress else True)

    def _advance(self, stage: str, n: int) -> None:
        self.counts[stage][0] += n
        self.bar.update(n)
        stage, (done, total) = next(
            ((s, c) for s, c in self.counts.items() if c[0] < c[1]), (stage, self.counts[stage])
        )
        self.bar.set_description_str(f"{stage:>12s} {done}/{total}")

    def _done_here(self, task: Task) -> bool:
        """Whether ``task`` was verified done here (its result recorded)."""
        if self.store.local is None:
            return False  # one request per marker and artefact: the workers do it in parallel
        keys = task.deps + task.unkeyed_deps
        upstream = [u for u in (self.results.get(k) for k in keys) if u is not None and u.ok]
        if len(upstream) != len(keys):
            return False
        result = done_result(task, self.store, upstream, self.rehash)
        if result is not None:
            self.results[task.key] = result
        return result is not None

    def submit(self, stage: str, groups: list[list[Task]], priority: int) -> None:
        self.counts[stage] = [0, sum(map(len, groups))]
        self.bar.total += self.counts[stage][1]
        batches: list[list[Task]] = []
        inputs: list[list] = []  # per batch: the results it needs that are here, then the futures of the others
        for group in groups:
            todo = [t for t in group if not self._done_here(t)]
            self._advance(stage, len(group) - len(todo))
            if not todo:
                continue
            needed = sorted({k for t in todo for k in (*t.deps, *t.unkeyed_deps, *t.reads)})
            known = [self.results[k] for k in needed if k in self.results]
            running = {id(f): f for f in (self.batch_of[k] for k in needed if k not in self.results)}
            batches.append(todo)
            inputs.append([known, *running.values()])
            if len(batches) == MESSAGE_BATCHES:
                self._send(stage, batches, inputs, priority)
                batches, inputs = [], []
        if batches:
            self._send(stage, batches, inputs, priority)

    def _send(self, stage: str, batches: list[list[Task]], inputs: list[list], priority: int) -> None:
        """``batches`` of ``stage`` to the scheduler in one message."""
        n = len(batches)
        futs = self.client.map(
            execute_batch_in_process,
            [pickled_tasks(todo) for todo in batches],
            [self.store.url] * n,
            inputs,
            [self.rehash] * n,
            [any(t.on_worker for t in todo) for todo in batches],
            priority=priority,
            key=[f"{stage}-{todo[0].key}" for todo in batches],
            pure=False,
        )
        for fut, todo in zip(futs, batches, strict=True):
            for t in todo:
                self.batch_of[t.key] = fut
            self.pending[fut.key] = _Batch(fut, stage, len(todo))

    def wait(self, keys: list[str] | None) -> None:
        """Wait for the batches running the tasks ``keys`` (None: every batch), then record their
        results, fetched in one gather."""
        if keys is None:
            futs = [b.future for b in self.pending.values()]
        else:
            futs = list({self.batch_of[k].key: self.batch_of[k] for k in keys if k not in self.results}.values())
        for fut in as_completed(futs):  # only that it is done: no result moves
            if fut.status == "error":
                fut.result()  # raises it now: a batch raises only for a bug of ours, or a worker lost for good
            batch = self.pending[fut.key]
            self._advance(batch.stage, batch.tasks)
        for fut, results in zip(futs, self.client.gather(futs), strict=True):
            del self.pending[fut.key]
            for r in results:
                self.results[r.key] = r
        if keys is None:
            self.bar.close()


@dataclass(frozen=True)
class _Batch:
    """A batch submitted whose result is not here yet."""

    future: Future
    stage: str
    tasks: int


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
