"""The wheel: every package under the one import root ``fleetdata``, nothing at the top level, and
a build that runs from a clean environment holding only the runtime dependencies (no test extra)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("pipeline", "schemas", "dags", "loaders", "anchors", "bench", "fleetdata")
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


def _runtime_site(tmp: Path) -> Path:
    """A folder of links to this environment's installed distributions minus the test extra and
    fleetdata itself: what `pip install fleetdata` would give, without downloading it again."""
    site = tmp / "deps"
    site.mkdir()
    skip = {"fleetdata", *TEST_EXTRA}
    for dist in metadata.distributions():
        if dist.metadata["Name"].lower() in skip:
            continue
        for f in dist.files or ():
            top = f.parts[0]
            if top.endswith(".pth") or top.startswith("__editable__") or top == "..":
                continue
            src = Path(dist.locate_file(top))
            if src.exists() and not (site / top).exists():
                (site / top).symlink_to(src)
    return site


def test_a_clean_install_builds_a_small_spec_and_has_no_top_level_packages(wheel: Path, tmp_path: Path):
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target), str(wheel)],
        check=True,
        timeout=300,
    )
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (site_packages,) = (venv / "lib").glob("python3*/site-packages")
    (site_packages / "fleetdata_test.pth").write_text(f"{target}\n{_runtime_site(tmp_path)}\n")
    python = venv / "bin" / "python"
    elsewhere = tmp_path / "cwd"  # not the repository: its folders must not be what gets imported
    elsewhere.mkdir()

    def run(*args: str, **kw) -> subprocess.CompletedProcess:
        return subprocess.run([str(python), *args], cwd=elsewhere, capture_output=True, text=True, timeout=600, **kw)

    probe = run("-c", "import fleetdata.pipeline, fleetdata.cli, sys; print(fleetdata.pipeline.__file__)")
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.strip().startswith(str(target))
    for name in ("pipeline", "schemas", "loaders", "dags", "anchors", "pytest"):
        assert run("-c", f"import {name}").returncode != 0, f"{name} is importable from a clean install"
    sample = tmp_path / "sample"
    generate(
        SampleDataConfig(out=sample, seed=1, minutes=0.34, width=160, height=90, datasets=("scand_spot",)),
        progress=False,
    )
    spec = tmp_path / "spot.yaml"
    spec.write_text(
        json.dumps(
            {
                "name": "spot",
                "sources": [
                    {
                        "dataset": "scand_spot",
                        "root": str(sample),
                        "glob": "scand/spot_*.bag",
                        "robot_instance": "spot-01",
                        "calibration": "calibration/{robot_instance}.json",
                    }
                ],
                "params": {"anchors": {"k": 4}},
            }
        )
    )
    build = run("-m", "fleetdata", "build", str(spec), "--out", str(tmp_path / "out"), "--workers", "1", "--quiet")
    assert build.returncode == 0, build.stdout + build.stderr
    assert run("-m", "fleetdata", "validate", str(tmp_path / "out")).returncode == 0
