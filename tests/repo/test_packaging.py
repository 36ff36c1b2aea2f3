"""The wheel: every package under the one import root ``fleetdata``, nothing at the top level, and
a build that runs from a clean environment holding only the runtime dependencies (no test extra)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from fleetdata.lockfile import closure, pins
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from tests.builds import source, write_spec
from tests.repo_packages import FOLDERS, REPO, SUBPACKAGES

TEST_EXTRA = ("pytest", "pytest-timeout", "hypothesis", "k-means-constrained")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of the repository's files (tracked or new, not ignored), built from a copy so that
    setuptools' build/ folder neither lands in the repository nor carries stale modules."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    listed = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, check=True, capture_output=True, text=True
    ).stdout.splitlines()
    for rel in listed:
        if (REPO / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, src / rel)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--wheel-dir",
            str(out),
            str(src),
        ],
        check=True,
        timeout=300,
    )
    (path,) = out.glob("fleetdata-*.whl")
    return path


def test_the_wheel_holds_every_module_under_fleetdata_only(wheel: Path):
    names = set(zipfile.ZipFile(wheel).namelist())
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"fleetdata"}
    for folder in FOLDERS:
        for path in (REPO / folder).rglob("*.py"):
            rel = path.relative_to(REPO)
            installed = rel if folder == "fleetdata" else Path("fleetdata") / rel
            assert installed.as_posix() in names, f"{rel} is not in the wheel (pyproject's package list)"
    assert {
        "fleetdata/schemas/datasets.yaml",
        "fleetdata/schemas/embodiments.yaml",
        "fleetdata/dags/specs/demo.yaml",
    } <= names


def _runtime_site(tmp: Path, only: set[str] | None = None) -> Path:
    """A folder of links to this environment's installed distributions minus the test extra and
    fleetdata itself: what `pip install fleetdata[build]` would give, without downloading it again;
    ``only``: just these distributions (canonical names)."""
    site = tmp / "deps"
    site.mkdir()
    skip = {"fleetdata", *TEST_EXTRA}
    for dist in metadata.distributions():
        name = canonicalize_name(dist.metadata["Name"])
        if name in skip or (only is not None and name not in only):
            continue
        for f in dist.files or ():
            top = f.parts[0]
            if top.endswith(".pth") or top.startswith("__editable__") or top == "..":
                continue
            src = Path(dist.locate_file(top))
            if src.exists() and not (site / top).exists():
                (site / top).symlink_to(src)
    return site


def _core_requirements() -> list[Requirement]:
    return [Requirement(r) for r in metadata.requires("fleetdata") or () if "extra ==" not in r]


def _clean_python(wheel: Path, tmp_path: Path, only: set[str] | None = None):
    """A venv holding the wheel and links to this environment's distributions (all but the test
    extra, or ``only`` those), and a runner of its python outside the repository."""
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target), str(wheel)],
        check=True,
        timeout=300,
    )
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (site_packages,) = (venv / "lib").glob("python3*/site-packages")
    (site_packages / "fleetdata_test.pth").write_text(f"{target}\n{_runtime_site(tmp_path, only)}\n")
    python = venv / "bin" / "python"
    elsewhere = tmp_path / "cwd"  # not the repository: its folders must not be what gets imported
    elsewhere.mkdir()

    def run(*args: str, **kw) -> subprocess.CompletedProcess:
        return subprocess.run([str(python), *args], cwd=elsewhere, capture_output=True, text=True, timeout=600, **kw)

    return target, run


def test_the_core_install_reads_shards_without_the_pipeline(wheel: Path, tmp_path: Path):
    core = {canonicalize_name(r.name) for r in _core_requirements()}
    assert core == {"numpy", "pyarrow", "fsspec", "pyyaml", "simplejpeg"}
    _, run = _clean_python(wheel, tmp_path, only=core)
    probe = run(
        "-c", "import fleetdata.loaders, fleetdata.schemas.shard_format.writer; print(fleetdata.loaders.load_index)"
    )
    assert probe.returncode == 0, probe.stderr
    for name in ("av", "cv2", "dask", "rosbags", "ortools", "torch"):
        assert run("-c", f"import {name}").returncode != 0, f"{name} is importable from the core install"
    needs_torch = run("-c", "import fleetdata.loaders as L; L.ShardStream")
    assert needs_torch.returncode != 0 and "pip install 'fleetdata[torch]'" in needs_torch.stderr
    (tmp_path / "cwd" / "spec.yaml").write_text((REPO / "dags" / "specs" / "demo.yaml").read_text())
    build = run("-m", "fleetdata", "build", "spec.yaml", "--out", "out")
    assert build.returncode == 2 and build.stderr.strip().count("\n") == 0, build.stderr
    assert "pip install 'fleetdata[build]'" in build.stderr


def test_the_oldest_pins_are_the_core_lower_bounds():
    oldest = pins(REPO / "constraints-oldest.txt")
    bounds = {}
    for req in _core_requirements():
        (spec,) = [s for s in req.specifier if s.operator == ">="]
        bounds[canonicalize_name(req.name)] = spec.version
    assert oldest == bounds


def test_the_lock_pins_exactly_what_is_installed():
    """constraints.txt is what `make setup` installs: a dependency added to pyproject.toml without
    `make lock` shows here as a package the lock does not pin."""
    installed = {canonicalize_name(k): v for k, v in closure().items()}
    assert pins(REPO / "constraints.txt") == installed


def test_a_clean_install_builds_a_small_spec_and_has_no_top_level_packages(wheel: Path, tmp_path: Path):
    target, run = _clean_python(wheel, tmp_path)
    probe = run("-c", "import fleetdata.pipeline, fleetdata.cli, sys; print(fleetdata.pipeline.__file__)")
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.strip().startswith(str(target))
    for name in (*SUBPACKAGES, "pytest"):
        assert run("-c", f"import {name}").returncode != 0, f"{name} is importable from a clean install"
    sample = tmp_path / "sample"
    generate(
        SampleDataConfig(out=sample, seed=1, minutes=0.34, width=160, height=90, datasets=("scand_spot",)),
        progress=False,
    )
    # the default split seed (the demo spec's shares) and 4 anchors for one short log
    params = {"split": {"seed": 0}, "anchors": {"k": 4}}
    spec = write_spec(tmp_path, name="spot", sources=[source("scand_spot", sample)], params=params)
    build = run("-m", "fleetdata", "build", str(spec), "--out", str(tmp_path / "out"), "--workers", "1", "--quiet")
    assert build.returncode == 0, build.stdout + build.stderr
    assert run("-m", "fleetdata", "validate", str(tmp_path / "out")).returncode == 0
