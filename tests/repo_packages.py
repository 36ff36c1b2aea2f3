"""The repository's package folders, read from ``pyproject.toml`` (its setuptools ``package-dir``
maps each top-level folder to ``fleetdata.<folder>``): the one list the tests use."""

from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_PACKAGE_DIR: dict[str, str] = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]

# Top-level folders holding packages, the import root's own folder (fleetdata/) included.
FOLDERS: tuple[str, ...] = tuple(sorted(set(_PACKAGE_DIR.values())))
# The folders installed as fleetdata.<name> subpackages (all but the import root's own).
SUBPACKAGES: tuple[str, ...] = tuple(f for f in FOLDERS if _PACKAGE_DIR.get("fleetdata") != f)
