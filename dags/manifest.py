"""``BUILD/manifest.json``: every artefact of a build with its checksum, and checks against it.

The manifest holds no times and no absolute paths, so two builds of the same inputs and
parameters, on a laptop or on a cluster, write the same bytes. Per artefact: path (relative to the
build root), sha256, rows, kind (a table name from ``schemas/`` or a file kind), producing stage,
task key and the keys of the tasks it was computed from.
"""

from __future__ import annotations

import json
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from dags.graph import STAGES
from dags.tasks import Task, TaskResult
from pipeline.atomic import write_json_atomic
from pipeline.digest import file_sha256
from schemas.tables import SCHEMA_VERSION, TABLES
from schemas.validate import SchemaError, validate_parquet


def code_version() -> str:
    try:
        return version("fleetdata")
    except PackageNotFoundError:
        return "unknown"


def write_manifest(root: Path, spec, product, refs, fingerprints, tasks: list[Task],
                   results: list[TaskResult]) -> dict:
    deps = {t.key: list(t.deps + t.unkeyed_deps) for t in tasks}
    artefacts = sorted(({**a, "stage": r.stage, "task": r.key, "inputs": deps[r.key]}
                        for r in results if r.ok for a in r.artefacts), key=lambda a: a["path"])
    manifest = {
        "build": spec.name, "product": product.name, "schema_version": SCHEMA_VERSION,
        "code": {"fleetdata": code_version(), "stages": {n: STAGES[n].version for n in product.stages}},
        "params": spec.params,
        "registry": spec.registry.document(),
        "sources": [{"dataset": r.dataset, "source": r.source, "robot_instance": r.robot_instance, "fingerprint": f}
                    for r, f in zip(refs, fingerprints)],
        "artefacts": artefacts,
        "failures": [{"stage": r.stage, "label": r.label, "error": r.error} for r in results if not r.ok],
    }
    write_json_atomic(manifest, root / "manifest.json")
    return manifest


def prune_stale(root: Path, manifest: dict) -> list[str]:
    """Remove files in the build's artefact folders that the manifest no longer lists (e.g. the
    timelines of a source taken out of the spec); returns what was removed."""
    listed = {a["path"] for a in manifest["artefacts"]}
    folders = {a["path"].split("/")[0] for a in manifest["artefacts"] if "/" in a["path"]}
    removed = []
    for folder in sorted(folders):
        for p in sorted((root / folder).rglob("*")):
            rel = p.relative_to(root).as_posix()
            if p.is_file() and rel not in listed:
                p.unlink()
                removed.append(rel)
    return removed


def validate_build(root: Path) -> list[str]:
    """Problems with a build: missing or changed artefacts, schema violations, row counts."""
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError) as exc:
        return [f"{root / 'manifest.json'}: cannot read manifest: {exc}"]
    problems = []
    for art in manifest["artefacts"]:
        path = root / art["path"]
        if not path.is_file():
            problems.append(f"{art['path']}: missing (stage {art['stage']})")
            continue
        if file_sha256(path) != art["sha256"]:
            problems.append(f"{art['path']}: sha256 differs from the manifest (stage {art['stage']})")
        if art["kind"] in TABLES:
            try:
                rows = validate_parquet(path, art["kind"])
            except SchemaError as exc:
                problems.append(str(exc))
                continue
            if art["rows"] is not None and rows != art["rows"]:
                problems.append(f"{art['path']}: {rows} rows, manifest says {art['rows']}")
    for failure in manifest.get("failures", []):
        problems.append(f"build recorded a failed task: {failure['stage']} [{failure['label']}]: {failure['error']}")
    return problems

