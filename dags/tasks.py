"""Content-keyed, resumable tasks: the unit the runner schedules.

A :class:`Task` names a stage function, its parameters and its inputs (plain values and upstream
task keys). Its ``key`` is a hash of the stage name and version, the parameters, the input
fingerprints and the upstream keys, so changing any of them changes the key and nothing else does.
A reduction (``content_keyed``) is also keyed by the content of its inputs: its marker records a
digest of every upstream artefact's checksum, and it is done only if that digest still holds and
no upstream task was re-made in this run (a restored or changed input re-runs it).

Executing a task (:func:`execute`) calls ``fn(root, *args, upstream=[results])``; the function
writes its artefacts atomically under the local ``root`` and returns a :class:`TaskOutput`. The
executor then hashes every artefact, publishes it and writes the task's marker
``.tasks/<stage>/<key>.json`` last, so a task either completed (marker present, checksums match)
or is re-run. The marker also records each artefact's signature (size and mtime_ns, or ETag), so
a later run verifies a done task without reading its artefacts unless a signature changed.

A build on an object store (:mod:`fleetdata.storage.store`) needs no shared disk: a task runs in a
temporary local folder holding what it reads (its inputs' artefacts, fetched), and its outputs are
uploaded one object at a time (each PUT atomic) before its marker, which is the task's commit, as
the manifest is the build's. URL sources are fetched into that folder. A task that raises
returns a failure record instead of raising, so the rest of the graph can go on.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

from fleetdata.schemas import layout
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.atomic import json_bytes
from fleetdata.storage.digest import file_sha256
from fleetdata.storage.store import Store, fetch_tree, is_remote, storage_failure


@dataclass(frozen=True)
class Artefact:
    path: str  # relative to the build root, posix
    kind: str  # table name (schemas/) or a file kind ("json", "npy", "tar", ...)
    rows: int | None = None


@dataclass(frozen=True)
class TaskOutput:
    artefacts: list[Artefact]
    payload: dict = field(default_factory=dict)  # JSON-able facts for downstream tasks


@dataclass(frozen=True)
class Task:
    stage: str
    stage_version: str
    label: str  # human-readable: what this task works on
    fn: Callable[..., TaskOutput]
    args: tuple = ()
    params: dict = field(default_factory=dict)
    fingerprint: str = ""  # content hash of the task's non-task inputs
    deps: tuple[str, ...] = ()
    # Upstream whose result is passed in but whose key is not part of this task's key, because
    # the part of it this task depends on is already in ``fingerprint`` (e.g. one dataset's scale).
    unkeyed_deps: tuple[str, ...] = ()
    tolerates_failed_upstream: bool = False  # reductions go on with what succeeded
    content_keyed: bool = False  # reductions: done only while their inputs' content is unchanged
    # Not in the key (what they hold is keyed through deps): tasks besides deps whose artefacts this
    # one reads, and its own earlier outputs it reads when present (both fetched for remote builds).
    reads: tuple[str, ...] = ()
    previous: tuple[str, ...] = ()
    fetch_kinds: tuple[str, ...] | None = None  # fetch only the input artefacts of these kinds (None: all)
    on_worker: bool = False  # run in the worker's thread, not a task process (StageDef.on_worker)

    @cached_property
    def key(self) -> str:
        blob = json.dumps(
            {
                "stage": self.stage,
                "version": self.stage_version,
                "params": self.params,
                "fingerprint": self.fingerprint,
                "deps": list(self.deps),
            },
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:20]


@dataclass(frozen=True)
class TaskResult:
    key: str
    stage: str
    label: str
    ok: bool
    skipped: bool  # completed in an earlier run and verified
    artefacts: list[dict]
    payload: dict
    error: str = ""
    seconds: float = 0.0
    cpu_seconds: float = 0.0  # CPU time of the thread that ran it (time.thread_time): work, not waiting


def marker_path(task: Task) -> str:
    """The task's marker, relative to the build root."""
    return layout.TASK_MARKER.format(stage=task.stage, key=task.key)


def inputs_digest(upstream: list[TaskResult]) -> str:
    """A digest of what a task reads: each upstream task's key, outcome and artefact checksums."""
    parts = sorted((u.key, u.ok, sorted((a["path"], a["sha256"]) for a in u.artefacts)) for u in upstream)
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:20]


def _verified(store: Store, marker: str, inputs: str | None, rehash: bool) -> tuple[dict | None, bool]:
    """(the marker's record if every artefact it lists still has its checksum and it was made
    from ``inputs`` (None: not content-keyed), else None; whether a recorded signature was stale).
    An artefact whose signature equals the one recorded at writing is taken as unchanged without
    reading it, unless ``rehash``; any other is hashed."""
    try:
        record = json.loads(store.read_bytes(marker))
    except (OSError, ValueError):
        return None, False
    if not isinstance(record, dict) or record.get("inputs") != inputs:
        return None, False
    stats = record.setdefault("stats", {})
    stale = False
    for art in record["artefacts"]:
        sig = store.signature(art["path"])
        if sig is None:
            return None, False
        if rehash or stats.get(art["path"]) != sig:
            if store.sha256(art["path"]) != art["sha256"]:
                return None, False
            stats[art["path"]], stale = sig, True
    return record, stale


def _local_source(ref: SourceRef, folder: Path) -> SourceRef:
    """``ref`` with its log and calibration copied from their URLs into ``folder`` (under their
    own names: readers tell formats by them). A log with companions is copied with them into one
    tree that keeps their places relative to the source root, since its reader finds them from the
    log's path. One that cannot be fetched becomes a local path with nothing there, which the
    ingest reports as a missing file."""

    def fetch(location, dest: Path):
        if location is None or not is_remote(location):
            return location
        try:
            return fetch_tree(str(location), dest)
        except OSError:
            return dest

    def own_name(location, sub: str) -> Path:
        return folder / sub / str(location).rstrip("/").rsplit("/", 1)[-1]

    calibration = fetch(ref.calibration, own_name(ref.calibration, "calibration"))
    if not ref.companions or not is_remote(ref.path):
        return replace(ref, path=fetch(ref.path, own_name(ref.path, "log")), calibration=calibration)
    root = str(ref.path).rstrip("/")[: -len(ref.source)]  # the source root, with its trailing slash

    def in_tree(location) -> Path:
        text = str(location).rstrip("/")
        return folder / "tree" / (text[len(root) :] if text.startswith(root) else text.rsplit("/", 1)[-1])

    companions = tuple(fetch(c, in_tree(c)) for c in ref.companions)
    return replace(ref, path=fetch(ref.path, in_tree(ref.path)), calibration=calibration, companions=companions)


@contextmanager
def _workspace(store: Store, task: Task, inputs: list[TaskResult]):
    """(local build root, args) to run ``task`` in: the build itself when it is on a local disk;
    else a temporary folder holding the artefacts of ``inputs`` (of the task's ``fetch_kinds``) and
    the task's ``previous`` files, fetched from the store. URL sources are fetched into it too."""
    remote_sources = any(isinstance(a, SourceRef) and is_remote(a.path) for a in task.args)
    if store.local is not None and not remote_sources:
        yield store.local, task.args
        return
    with tempfile.TemporaryDirectory(prefix="fleetdata-task-") as tmp:
        work = Path(tmp)
        root = store.local if store.local is not None else work / "build"
        if store.local is None:
            root.mkdir()
            kinds = task.fetch_kinds
            wanted = sorted(
                {a["path"] for r in inputs if r.ok for a in r.artefacts if kinds is None or a["kind"] in kinds}
            )
            store.get_files(wanted + [rel for rel in task.previous if store.exists(rel)], root)
        args = tuple(_local_source(a, work / "sources") if isinstance(a, SourceRef) else a for a in task.args)
        yield root, args


# Starts the error of a task that failed for the build's storage (storage.store.storage_failure):
# the runner ends the build with that one line instead of reporting a task failure.
STORAGE_FAILURE = "build storage: "


def failure(task: Task, error: str, seconds: float = 0.0) -> TaskResult:
    """The result of ``task`` failed with ``error``."""
    return TaskResult(task.key, task.stage, task.label, False, False, [], {}, error, seconds)


def keyed_upstream(task: Task, upstream: list[TaskResult]) -> list[TaskResult]:
    """The results of ``task.deps`` among ``upstream``: what a content-keyed task is keyed by (an
    unkeyed dep's part that matters is in its fingerprint, so its other bytes re-run nothing)."""
    deps = set(task.deps)
    return [u for u in upstream if u.key in deps]


def done_result(task: Task, store: Store, upstream: list[TaskResult], rehash: bool = False) -> TaskResult | None:
    """The skipped result of ``task`` if its marker says it is done and its artefacts verify
    (see :func:`_verified`), else None (run it). A content-keyed task is done only if made from
    the same inputs and no upstream it is keyed by was re-made in this run."""
    keyed = keyed_upstream(task, upstream)
    return _done(task, store, keyed, inputs_digest(keyed) if task.content_keyed else None, rehash)


def _done(task: Task, store: Store, upstream: list[TaskResult], inputs: str | None, rehash: bool) -> TaskResult | None:
    """:func:`done_result` given the task's ``inputs`` digest (None: not content-keyed)."""
    start = time.perf_counter()
    # An upstream re-made in this run was missing or changed before: what this reduction read
    # then is not known to be what is there now, so it re-runs even if the bytes came back equal.
    if task.content_keyed and any(not u.skipped for u in upstream):
        return None
    marker = marker_path(task)
    record, stale = _verified(store, marker, inputs, rehash)
    if record is None:
        return None
    if stale:  # same bytes, new signatures (a copied build): record them, so the next run reads nothing
        store.write_bytes(marker, json_bytes(record))
    return TaskResult(
        task.key,
        task.stage,
        task.label,
        True,
        True,
        record["artefacts"],
        record["payload"],
        seconds=time.perf_counter() - start,
    )


def execute(
    task: Task, root: str, upstream: list[TaskResult], reads: Sequence[TaskResult] = (), rehash: bool = False
) -> TaskResult:
    """Run a task unless a verified marker says it is done; never raises. ``root``: the build's
    location (path or URL); ``reads``: results of tasks besides ``upstream`` whose artefacts the
    task reads; ``rehash``: verify done tasks' artefacts by content, not by signature."""
    failed = [u for u in upstream if not u.ok]
    if failed and not task.tolerates_failed_upstream:
        return failure(task, f"not run: upstream {failed[0].stage} failed ({failed[0].error})")
    store = Store(root)
    start, cpu_start = time.perf_counter(), time.thread_time()
    keyed = keyed_upstream(task, upstream)
    inputs = inputs_digest(keyed) if task.content_keyed else None
    try:
        done = _done(task, store, keyed, inputs, rehash)
    except Exception as exc:
        if (storage := storage_failure(exc)) is None:
            raise
        return failure(task, f"{STORAGE_FAILURE}{storage}", time.perf_counter() - start)
    if done is not None:
        return done
    try:
        with _workspace(store, task, [*upstream, *reads]) as (local_root, args):
            out = task.fn(local_root, *args, upstream=upstream, **task.params)
            artefacts = [
                {"path": a.path, "kind": a.kind, "rows": a.rows, "sha256": file_sha256(local_root / a.path)}
                for a in out.artefacts
            ]
            stats = store.put_files(local_root, [a.path for a in out.artefacts])
    except Exception as exc:  # noqa: BLE001 - a failing task is reported, not fatal to the build
        if (storage := storage_failure(exc)) is not None:  # the build's disk or store, not the task
            return failure(task, f"{STORAGE_FAILURE}{storage}", time.perf_counter() - start)
        detail = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        return failure(task, f"{detail}{where}", time.perf_counter() - start)
    # Outputs made without some failed upstream are not final: no marker, so the next run redoes them.
    if not failed:
        record = {
            "stage": task.stage,
            "key": task.key,
            "label": task.label,
            "deps": list(task.deps),
            "inputs": inputs,
            "artefacts": artefacts,
            "payload": out.payload,
            "stats": stats,
        }
        try:
            store.write_bytes(marker_path(task), json_bytes(record))  # last: the task's commit
        except Exception as exc:
            if (storage := storage_failure(exc)) is None:
                raise
            return failure(task, f"{STORAGE_FAILURE}{storage}", time.perf_counter() - start)
    return TaskResult(
        task.key,
        task.stage,
        task.label,
        True,
        False,
        artefacts,
        out.payload,
        seconds=time.perf_counter() - start,
        cpu_seconds=time.thread_time() - cpu_start,
    )


def execute_batch(
    tasks: list[Task], root: str, inputs: list[list[TaskResult]], rehash: bool = False
) -> list[TaskResult]:
    """:func:`execute` each of ``tasks`` in order (one cluster task for many: dask's per-task
    overhead would dominate at SideWalks-300's 48,508 segments); ``inputs``: the result lists of
    the batches holding their ``deps``, ``unkeyed_deps`` and ``reads``."""
    by_key = {r.key: r for batch in inputs for r in batch}
    out = []
    for task in tasks:
        upstream = [by_key[k] for k in task.deps + task.unkeyed_deps]
        reads = [by_key[k] for k in task.reads if k in by_key]
        result = execute(task, root, upstream, reads, rehash)
        by_key[task.key] = result
        out.append(result)
    return out
