"""Content-keyed, resumable tasks: the unit the runner schedules.

A :class:`Task` names a stage function, its parameters and its inputs (plain values and upstream
task keys). Its ``key`` is a hash of the stage name and version, the parameters, the input
fingerprints and the upstream keys, so changing any of them changes the key and nothing else does.
A reduction (``content_keyed``) is also keyed by the content of its inputs: its marker records a
digest of every upstream artefact's checksum, and it is done only if that digest still holds and
no upstream task was re-made in this run (a restored or changed input re-runs it).

Executing a task (:func:`execute`) calls ``fn(ctx, *args, upstream=[payloads])``; the function
writes its artefacts atomically under the build root and returns a :class:`TaskOutput`. The runner
then hashes every artefact and writes the task's marker ``.tasks/<stage>/<key>.json`` last, so a
task either completed (marker present, checksums match) or is re-run. A task that raises returns a
failure record instead of raising, so the rest of the graph can go on.
"""

from __future__ import annotations

import hashlib
import json
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from fleetdata.pipeline.digest import file_sha256
from fleetdata.schemas import layout
from fleetdata.schemas.atomic import write_json_atomic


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

    @property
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


def marker_path(root: Path, task: Task) -> Path:
    return root / layout.TASK_MARKER.format(stage=task.stage, key=task.key)


def inputs_digest(upstream: list[TaskResult]) -> str:
    """A digest of what a task reads: each upstream task's key, outcome and artefact checksums."""
    parts = sorted((u.key, u.ok, sorted((a["path"], a["sha256"]) for a in u.artefacts)) for u in upstream)
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:20]


def _verified(root: Path, marker: Path, inputs: str | None) -> dict | None:
    """The marker's record if every artefact it lists still has its checksum and it was made
    from ``inputs`` (None: not content-keyed), else None."""
    try:
        record = json.loads(marker.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("inputs") != inputs:
        return None
    for art in record["artefacts"]:
        p = root / art["path"]
        if not p.is_file() or file_sha256(p) != art["sha256"]:
            return None
    return record


def execute(task: Task, root: str, upstream: list[TaskResult]) -> TaskResult:
    """Run a task unless a verified marker says it is done; never raises."""
    failed = [u for u in upstream if not u.ok]
    if failed and not task.tolerates_failed_upstream:
        return TaskResult(
            task.key,
            task.stage,
            task.label,
            False,
            False,
            [],
            {},
            f"not run: upstream {failed[0].stage} failed ({failed[0].error})",
        )
    root_path = Path(root)
    marker = marker_path(root_path, task)
    start = time.perf_counter()
    inputs = inputs_digest(upstream) if task.content_keyed else None
    # An upstream re-made in this run was missing or changed before: what this reduction read
    # then is not known to be what is there now, so it re-runs even if the bytes came back equal.
    remade = task.content_keyed and any(not u.skipped for u in upstream)
    record = _verified(root_path, marker, inputs) if marker.exists() and not remade else None
    if record is not None:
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
    try:
        out = task.fn(root_path, *task.args, upstream=upstream, **task.params)
        artefacts = [
            {"path": a.path, "kind": a.kind, "rows": a.rows, "sha256": file_sha256(root_path / a.path)}
            for a in out.artefacts
        ]
    except Exception as exc:  # noqa: BLE001 - a failing task is reported, not fatal to the build
        detail = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        return TaskResult(
            task.key, task.stage, task.label, False, False, [], {}, f"{detail}{where}", time.perf_counter() - start
        )
    # Outputs made without some failed upstream are not final: no marker, so the next run redoes them.
    if not failed:
        write_json_atomic(
            {
                "stage": task.stage,
                "key": task.key,
                "label": task.label,
                "deps": list(task.deps),
                "inputs": inputs,
                "artefacts": artefacts,
                "payload": out.payload,
            },
            marker,
        )
    return TaskResult(
        task.key, task.stage, task.label, True, False, artefacts, out.payload, seconds=time.perf_counter() - start
    )
