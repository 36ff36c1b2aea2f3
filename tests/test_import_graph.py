"""The one-way package graph of DESIGN.md: ``schemas`` <- ``pipeline``, ``anchors``, ``loaders`` <-
``dags`` <- CLI. Every import statement of every source file counts, function-level ones included
(a lazy import is still a dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The files that break the rules today, each about to move out of its package (issue #17): the CLI
# sits above dags/, the end-to-end bench goes to bench/, the loader example to examples/.
EXEMPT = {
    "pipeline": ("pipeline/cli.py", "pipeline/e2e_bench.py"),
    "loaders": ("loaders/examples/",),
}
FORBIDDEN = {
    "schemas": {"pipeline", "dags", "loaders", "anchors"},
    "loaders": {"pipeline", "dags"},
    "anchors": {"pipeline", "dags"},
    "pipeline": {"dags"},
}


def imported_packages(path: Path, root: Path = ROOT) -> set[str]:
    """Top-level names of every module the file ``path`` (under ``root``) imports; a relative
    import names the file's own top-level package (it cannot reach above it)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    own = path.relative_to(root).parts[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            out.add(own if node.level else node.module.split(".")[0])
    return out


def violations(package: str) -> list[str]:
    exempt = EXEMPT.get(package, ())
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(exempt):
            continue
        bad = imported_packages(path) & FORBIDDEN[package]
        found += [f"{rel} imports {name}" for name in sorted(bad)]
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_downwards(package):
    assert violations(package) == []


def test_exempt_files_exist():
    """An exemption for a file that moved or went would silently widen the rule."""
    for rels in EXEMPT.values():
        for rel in rels:
            assert (ROOT / rel).exists(), rel


def test_walker_sees_function_level_and_relative_imports(tmp_path):
    (tmp_path / "anchors").mkdir()
    module = tmp_path / "anchors" / "m.py"
    module.write_text("from .blocks import x\n\n\ndef f():\n    import pipeline.labels\n")
    assert imported_packages(module, tmp_path) == {"anchors", "pipeline"}
