"""The tree stays clean under the project's ruff and mypy configuration (pyproject.toml), as `make lint` checks."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.repo_packages import REPO

RUFF = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")


@pytest.mark.skipif(RUFF is None, reason="ruff is in the test extra; not installed here")
@pytest.mark.parametrize("args", [["check", "."], ["format", "--check", "."]], ids=["check", "format"])
def test_ruff_is_clean(args):
    run = subprocess.run([RUFF, *args], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr


MYPY = importlib.util.find_spec("mypy")


def strict_package_modules() -> list[str]:
    """Every module of the strict packages (schemas/, loaders/, storage/) under its installed name."""
    from fleetdata.typecheck import STRICT_PACKAGES, package_dirs

    folders = package_dirs(REPO / "pyproject.toml")
    out = []
    for pkg in STRICT_PACKAGES:
        for path in sorted((REPO / folders[pkg]).rglob("*.py")):
            parts = path.relative_to(REPO / folders[pkg]).with_suffix("").parts
            out.append(".".join((pkg, *parts[:-1])) if parts[-1] == "__init__" else ".".join((pkg, *parts)))
    return out


@pytest.mark.skipif(MYPY is None, reason="mypy is in the test extra; not installed here")
def test_the_strict_packages_get_every_flag_of_mypy_strict():
    """pyproject.toml cannot say `strict` per module: it lists the flags, and must list all the
    installed mypy's --strict sets (a newer mypy may add some)."""
    from mypy.main import process_options
    from mypy.options import PER_MODULE_OPTIONS

    _, default = process_options(["-c", "pass"])
    _, strict = process_options(["--strict", "-c", "pass"])
    _, ours = process_options(["--config-file", str(REPO / "pyproject.toml"), "-c", "pass"])
    flags = sorted(f for f in PER_MODULE_OPTIONS if getattr(strict, f) != getattr(default, f))
    assert "disallow_untyped_defs" in flags
    modules = strict_package_modules()
    assert "fleetdata.schemas.shard_format.reader" in modules and "fleetdata.loaders" in modules
    for module in modules:
        options = ours.clone_for_module(module)
        assert [f for f in flags if getattr(options, f) != getattr(strict, f)] == [], module
        assert not options.ignore_errors, module


def test_the_typecheck_tree_mirrors_the_installed_layout(tmp_path):
    from fleetdata.typecheck import link_tree

    root = tmp_path / "fleetdata"
    root.mkdir()
    (root / "gone.py").symlink_to(REPO / "README.md")  # a link a since-removed module left
    (root / "schemas").symlink_to(REPO / "loaders")  # a link to the wrong folder
    link_tree(REPO, tmp_path)
    assert (root / "schemas").resolve() == REPO / "schemas" and (root / "loaders").resolve() == REPO / "loaders"
    assert (root / "typecheck.py").resolve() == REPO / "fleetdata" / "typecheck.py"
    assert (root / "pipeline" / "shards" / "stage.py").is_file() and not (root / "gone.py").is_symlink()
    link_tree(REPO, tmp_path)  # idempotent
    assert (root / "schemas").resolve() == REPO / "schemas"


# Cold (no cache in build/typecheck, as in CI): ~40 s of CPU, 42 s on 2 idle cores, 90 s on busy ones; warm: ~2 s.
@pytest.mark.skipif(MYPY is None, reason="mypy is in the test extra; not installed here")
def test_mypy_is_clean_strict_on_the_public_api_and_by_default_elsewhere():
    run = subprocess.run(
        [sys.executable, "-m", "fleetdata.typecheck"], cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stdout + run.stderr
