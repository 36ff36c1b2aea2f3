"""``BUILD/manifest.json``: every artefact of a build with its checksum, and checks against it.

The manifest holds no times and no absolute paths, so two builds of the same inputs and
parameters, on a laptop, on a cluster or on an object store, write the same bytes. Per artefact:
path (relative to the build root), sha256, rows, kind (a table name from ``schemas/`` or a file
kind), producing stage and task key; every completed task (stage, key, the keys of the tasks
it was computed from), whose marker ``.tasks/<stage>/<key>.json`` must agree with it; and
``fitted``: per stage that fits a quantity to the data (normalize's scales, the anchors), the
splits, episodes and samples it saw and the artefacts that hold it (train only: val, eval and
test samples never feed a fitted quantity).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from fleetdata import package_version
from fleetdata.dags.graph import PRODUCTS, STAGES
from fleetdata.dags.lock import LOCK_NAME
from fleetdata.dags.stages import report_output
from fleetdata.dags.tasks import Task, TaskResult
from fleetdata.schemas import layout
from fleetdata.schemas.tables import SCHEMA_VERSION, TABLES
from fleetdata.schemas.validate import SchemaError, validate_parquet
from fleetdata.storage.atomic import json_bytes
from fleetdata.storage.digest import file_sha256
from fleetdata.storage.store import Store


def build_identity(name: str, product, params: dict) -> dict:
    """What names a build, in its manifest and in its report (the report task gets it before the
    manifest exists): build name, product, schema and code versions, the stages run (fewer than the
    product's with ``--until``, then named in ``until``) and the parameters."""
    whole = PRODUCTS[product.name].stages
    return {
        "build": name,
        "product": product.name,
        "schema_version": SCHEMA_VERSION,
        "code": {"fleetdata": package_version(), "stages": {n: STAGES[n].version for n in product.stages}},
        "until": None if tuple(product.stages) == tuple(whole) else product.stages[-1],
        "params": params,
    }


def write_manifest(
    store: Store, spec, product, refs, fingerprints, tasks: list[Task], results: list[TaskResult]
) -> dict:
    artefacts = sorted(
        ({**a, "stage": r.stage, "task": r.key} for r in results if r.ok for a in r.artefacts),
        key=lambda a: a["path"],
    )
    manifest = {
        **build_identity(spec.name, product, spec.params),
        "registry": spec.registry.document(),
        "sources": [
            {"dataset": r.dataset, "source": r.source, "robot_instance": r.robot_instance, "fingerprint": f}
            for r, f in zip(refs, fingerprints)
        ],
        "artefacts": artefacts,
        "tasks": _completed(tasks, results),
        "fitted": {
            r.stage: {**r.payload["fitted_on"], "artefacts": sorted(a["path"] for a in r.artefacts)}
            for r in sorted(results, key=lambda r: r.stage)
            if r.ok and "fitted_on" in r.payload
        },
        "failures": [{"stage": r.stage, "label": r.label, "error": r.error} for r in results if not r.ok],
    }
    store.write_bytes(layout.MANIFEST, json_bytes(manifest, compact=True))
    return manifest


def record_report(location: str | Path, summary: dict) -> bool:
    """After a standalone report of the build at ``location`` (``summary``: what
    :func:`fleetdata.pipeline.report.stage.build_report` returned), point the manifest's report
    artefacts and the report task's marker (where it wrote one) at the files just written, so
    ``validate`` passes and the next build takes the report as done. Returns False (nothing
    changed) when the build ran no report task (``--until`` an earlier stage: report/ is no artefact)."""
    store = Store(location)
    manifest = json.loads(store.read_bytes(layout.MANIFEST))
    keys = [t["key"] for t in manifest.get("tasks", []) if t["stage"] == "report"]
    keys += [a["task"] for a in manifest["artefacts"] if a["stage"] == "report"]  # a report made beside a failure
    if not keys:
        return False
    output = report_output(summary)
    artefacts = [
        {"path": a.path, "kind": a.kind, "rows": a.rows, "sha256": store.sha256(a.path)} for a in output.artefacts
    ]
    marker = layout.TASK_MARKER.format(stage="report", key=keys[0])
    if store.exists(marker):
        record = json.loads(store.read_bytes(marker))
        stats = {a.path: store.signature(a.path) for a in output.artefacts}
        record.update(artefacts=artefacts, payload=output.payload, stats=stats)
        store.write_bytes(marker, json_bytes(record))
    kept = [a for a in manifest["artefacts"] if a["stage"] != "report"]
    manifest["artefacts"] = sorted(
        kept + [{**a, "stage": "report", "task": keys[0]} for a in artefacts], key=lambda a: a["path"]
    )
    store.write_bytes(layout.MANIFEST, json_bytes(manifest, compact=True))  # last, as in a build
    return True


def _completed(tasks: list[Task], results: list[TaskResult]) -> list[dict]:
    """The tasks that wrote a marker: succeeded with every upstream succeeded (see dags.tasks),
    each with the keys of the tasks it was computed from."""
    ok = {r.key for r in results if r.ok}
    return [
        {"stage": t.stage, "key": t.key, "inputs": list(t.deps + t.unkeyed_deps)}
        for t in tasks
        if t.key in ok and all(d in ok for d in t.deps + t.unkeyed_deps)
    ]


def _unlisted_in_folders(store: Store, manifest: dict) -> list[str]:
    """Files in the build's artefact folders (the top-level folders of listed artefacts) that the
    manifest does not list, sorted."""
    listed = {a["path"] for a in manifest["artefacts"]}
    folders = {a["path"].split("/")[0] for a in manifest["artefacts"] if "/" in a["path"]}
    return [rel for folder in sorted(folders) for rel in sorted(store.find(folder)) if rel not in listed]


def prune_stale(store: Store, manifest: dict) -> list[str]:
    """Remove files in the build's artefact folders that the manifest no longer lists (e.g. the
    timelines of a source taken out of the spec); returns what was removed."""
    removed = _unlisted_in_folders(store, manifest)
    for rel in removed:
        store.rm(rel)
    return removed


def _extra_files(store: Store, manifest: dict) -> list[str]:
    """Problems for files the manifest does not list: in its artefact folders, or at the build
    root other than the manifest itself and the lock (task markers live apart, in .tasks/)."""
    listed = {a["path"] for a in manifest["artefacts"]} | {layout.MANIFEST, LOCK_NAME}
    top = [name for name in store.top_level_files() if name not in listed]
    return [f"{rel}: not listed in the manifest" for rel in top + _unlisted_in_folders(store, manifest)]


def _marker_problem(store: Store, stage: str, key: str, listed: set) -> str | None:
    """What is wrong with one task's marker, if anything: missing, unreadable, or naming other
    artefacts or checksums than the manifest's ``listed`` ``(path, sha256)`` for that task."""
    rel = layout.TASK_MARKER.format(stage=stage, key=key)
    try:
        record = json.loads(store.read_bytes(rel))
        recorded = {(a["path"], a["sha256"]) for a in record["artefacts"]}
    except FileNotFoundError:
        return f"{rel}: task marker missing (stage {stage})"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"{rel}: task marker unreadable (stage {stage}): {type(exc).__name__}: {exc}"
    if record.get("key") != key or record.get("stage") != stage or recorded != listed:
        differ = sorted(p for p, _ in recorded ^ listed)
        return f"{rel}: task marker disagrees with the manifest (stage {stage}): {', '.join(differ) or 'key'}"
    return None


def _marker_problems(store: Store, manifest: dict) -> list[str]:
    """One problem per completed task whose marker is missing, unreadable or tampered (tasks that
    ran beside a failed upstream have none and are not listed; a manifest from before the task
    list lists none)."""
    by_task: dict[tuple[str, str], set] = {(t["stage"], t["key"]): set() for t in manifest.get("tasks", [])}
    for a in manifest["artefacts"]:
        if (a["stage"], a["task"]) in by_task:
            by_task[a["stage"], a["task"]].add((a["path"], a["sha256"]))
    problems = (_marker_problem(store, stage, key, listed) for (stage, key), listed in sorted(by_task.items()))
    return [p for p in problems if p]


def validate_build(location: str | Path) -> list[str]:
    """Problems with a build (a folder or URL), one line each naming the file: missing or changed
    artefacts, schema violations, row counts, files the manifest does not list, task markers
    missing, unreadable or disagreeing with the manifest, and failed tasks. A clean build has
    none. Every artefact is read (on an object store, fetched one at a time)."""
    store = Store(location)
    try:
        manifest = json.loads(store.read_bytes(layout.MANIFEST))
    except (OSError, ValueError) as exc:
        return [f"{store.url_of(layout.MANIFEST)}: cannot read manifest: {exc}"]
    problems = []
    with tempfile.TemporaryDirectory(prefix="fleetdata-validate-") as tmp:
        for art in manifest["artefacts"]:
            problems += _artefact_problems(store, art, Path(tmp))
    problems += _extra_files(store, manifest) + _marker_problems(store, manifest)
    for failure in manifest.get("failures", []):
        problems.append(f"build recorded a failed task: {failure['stage']} [{failure['label']}]: {failure['error']}")
    return problems


def _artefact_problems(store: Store, art: dict, scratch: Path) -> list[str]:
    """One artefact's problems: missing, changed, or (tables) against its schema and row count."""
    if not store.exists(art["path"]):
        return [f"{art['path']}: missing (stage {art['stage']})"]
    path = store.local / art["path"] if store.local is not None else scratch / "artefact"
    if store.local is None:
        store.get_file(art["path"], path)
    problems = []
    if file_sha256(path) != art["sha256"]:
        problems.append(f"{art['path']}: sha256 differs from the manifest (stage {art['stage']})")
    if art["kind"] in TABLES:
        try:
            rows = validate_parquet(path, art["kind"])
        except SchemaError as exc:
            return problems + [str(exc).replace(str(path), art["path"])]
        if art["rows"] is not None and rows != art["rows"]:
            problems.append(f"{art['path']}: {rows} rows, manifest says {art['rows']}")
    return problems
