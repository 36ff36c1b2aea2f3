"""Run mypy over the package as it installs (``make typecheck``; ``make lint`` runs it too).

The top-level folders install under one import root (``pyproject.toml [tool.setuptools]
package-dir``: ``schemas/`` is ``fleetdata.schemas``), which mypy cannot see from the editable
install. :func:`link_tree` mirrors that mapping as a tree of symlinks under ``build/typecheck``;
``python -m fleetdata.typecheck [MYPY ARGS]`` builds it and runs mypy there with the repository's
``[tool.mypy]`` configuration and its cache under ``build/``, so a second run only rechecks what
changed. Without arguments it checks the whole package: :data:`STRICT_PACKAGES` (the public API and
the I/O under it) with every flag of ``mypy --strict``, the rest with mypy's defaults; the exit
status is mypy's. A development tool: it checks the checkout
this module lives in, with mypy from the ``test`` extra.
"""

from __future__ import annotations

import os
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TREE = REPO / "build" / "typecheck"
STRICT_PACKAGES = ("fleetdata.schemas", "fleetdata.loaders", "fleetdata.storage")


def package_dirs(pyproject: Path) -> dict[str, str]:
    """Top-level ``fleetdata.<name>`` package -> its folder, from ``[tool.setuptools] package-dir``."""
    mapping = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-dir"]
    return {pkg: folder for pkg, folder in mapping.items() if pkg.count(".") == 1}


def link_tree(repo: Path, tree: Path) -> Path:
    """Make ``tree/fleetdata`` the installed layout: the root package's modules and each mapped
    folder as symlinks into ``repo``. Idempotent; links left from an older mapping are replaced."""
    root = tree / "fleetdata"
    root.mkdir(parents=True, exist_ok=True)
    wanted = {p.name: p for p in (repo / "fleetdata").glob("*.py")}
    wanted |= {pkg.split(".", 1)[1]: repo / folder for pkg, folder in package_dirs(repo / "pyproject.toml").items()}
    for entry in root.iterdir():
        if entry.name not in wanted or entry.resolve() != wanted[entry.name]:
            entry.unlink()
    for name, target in wanted.items():
        if not (root / name).is_symlink():
            (root / name).symlink_to(target)
    return tree


def mypy_args(argv: list[str]) -> list[str]:
    """mypy's command line: the repository's configuration and cache, then ``argv`` or the whole
    package."""
    targets = argv or ["-p", "fleetdata"]
    return ["--config-file", str(REPO / "pyproject.toml"), "--cache-dir", str(TREE / ".mypy_cache"), *targets]


def main(argv: list[str]) -> int:
    from mypy import api  # the test extra's: importing this module needs only the core install

    # mypy resolves fleetdata.* from the working directory: the symlink tree, not the repository.
    os.chdir(link_tree(REPO, TREE))
    out, err, status = api.run(mypy_args(argv))
    sys.stdout.write(out)
    sys.stderr.write(err)
    return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
