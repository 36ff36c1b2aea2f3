"""docs/design.md names a file for every concern: every file it names exists, and every module of
the packages (``__init__`` aside) is named (directly, through a sibling list or a glob)."""

from __future__ import annotations

import re
from pathlib import Path

from tests.repo_packages import FOLDERS, REPO


def _named_paths() -> set[Path]:
    """Files named in the concern table; a bare name (`reader.py`) is a sibling of the cell's
    previous path, a glob names every file it matches."""
    text = (REPO / "docs" / "design.md").read_text()
    table = text.split("## Where each concern lives", 1)[1].split("\n## ", 1)[0]
    named: set[Path] = set()
    for line in table.splitlines():
        if not line.startswith("| ") or line.startswith("| concern") or line.startswith("|---"):
            continue
        cell = line.rstrip(" |").split(" | ", 1)[1]
        folder = None
        for token in re.findall(r"`([^`\s]+)`", cell):
            if "/" in token:
                path, folder = REPO / token, (REPO / token).parent
            elif folder is not None and "." in token:
                path = folder / token
            else:
                continue
            found = set(path.parent.glob(path.name)) if "*" in path.name else {path}
            assert found and all(p.exists() for p in found), f"docs/design.md names {token}, which does not exist"
            named |= found
    return named


def test_every_named_file_exists_and_every_module_is_named():
    named = _named_paths()
    modules = {p for pkg in FOLDERS for p in (REPO / pkg).rglob("*.py") if p.name not in ("__init__.py", "__main__.py")}
    unnamed = sorted(str(p.relative_to(REPO)) for p in modules if p not in named)
    assert not unnamed, f"modules docs/design.md does not place: {unnamed}"
