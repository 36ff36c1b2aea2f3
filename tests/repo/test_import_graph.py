"""The one-way package graph of docs/design.md: ``storage`` <- ``schemas`` <- ``pipeline``, ``anchors``, ``loaders`` <-
``evaluation`` (which reads builds as the loaders do, never through the pipeline) and ``dags`` <- CLI
and ``bench``, all under the one import root ``fleetdata``. Every import
statement of every source file counts, function-level ones included (a lazy import is still a
dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.repo_packages import REPO, SUBPACKAGES

ROOT = REPO
PACKAGES = SUBPACKAGES
FORBIDDEN = {
    "storage": {"schemas", "pipeline", "dags", "loaders", "anchors", "evaluation", "bench", "cli"},
    "schemas": {"pipeline", "dags", "loaders", "anchors", "evaluation", "bench", "cli"},
    "loaders": {"pipeline", "dags", "evaluation", "bench", "cli"},
    "anchors": {"pipeline", "dags", "evaluation", "bench", "cli"},
    "evaluation": {"pipeline", "dags", "bench", "cli"},
    "pipeline": {"dags", "evaluation", "bench", "cli"},
    "dags": {"bench", "cli"},
}


def imported_packages(path: Path, root: Path = ROOT) -> set[str]:
    """The project packages (``fleetdata.<name>`` -> name) every import of the file ``path`` (under
    ``root``) names; a relative import names the file's own top-level package (it cannot reach
    above it); an import of a project package without the ``fleetdata.`` root counts as
    ``"unrooted:<name>"``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    own = path.relative_to(root).parts[0]
    modules = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            modules.append(f"fleetdata.{own}" if node.level else node.module)
    out = set()
    for module in modules:
        parts = module.split(".")
        if parts[0] == "fleetdata" and len(parts) > 1:
            out.add(parts[1])
        elif parts[0] in PACKAGES:
            out.add(f"unrooted:{parts[0]}")
    return out


def violations(package: str) -> list[str]:
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        bad = imported_packages(path) & FORBIDDEN[package]
        found += [f"{rel} imports {name}" for name in sorted(bad)]
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_downwards(package):
    assert violations(package) == []


def test_every_import_goes_through_the_fleetdata_root():
    """`import pipeline` would load a second copy of a module next to `fleetdata.pipeline` (and
    does not exist in an installed wheel)."""
    files = [p for folder in (*PACKAGES, "fleetdata", "tests", "examples") for p in (ROOT / folder).rglob("*.py")]
    unrooted = [
        f"{p.relative_to(ROOT)}: {sorted(n for n in imported_packages(p) if n.startswith('unrooted:'))}"
        for p in files
        if any(n.startswith("unrooted:") for n in imported_packages(p))
    ]
    assert unrooted == []


def test_walker_sees_function_level_and_relative_imports(tmp_path):
    (tmp_path / "anchors").mkdir()
    module = tmp_path / "anchors" / "m.py"
    module.write_text("from .blocks import x\n\n\ndef f():\n    import fleetdata.pipeline.labels\n    import dags\n")
    assert imported_packages(module, tmp_path) == {"anchors", "pipeline", "unrooted:dags"}
