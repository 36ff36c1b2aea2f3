"""One build at a time per build folder: a second build into a live build's folder refuses at once,
the first completes untouched, and the lock dies with its holder (even on SIGKILL)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fleetdata.dags.lock import BuildLock, BuildLocked
from fleetdata.dags.manifest import validate_build
from fleetdata.dags.runner import run_build
from tests.builds import write_spec


def _wait_for_holder(out: Path, proc: subprocess.Popen) -> None:
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        lock = out / ".lock"
        if lock.exists() and lock.read_text().strip() and list((out / ".tasks").rglob("*.json")):
            return
        time.sleep(0.05)
    raise AssertionError("the first build never got going")


def test_a_second_build_into_a_live_build_folder_refuses(sample_dir: Path, tmp_path: Path):
    spec = write_spec(tmp_path, root=sample_dir)
    out = tmp_path / "build"
    cmd = [sys.executable, "-m", "fleetdata.cli", "build", str(spec), "--out", str(out), "--workers", "1", "--quiet"]
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for_holder(out, first)
    with pytest.raises(BuildLocked, match=f"pid {first.pid}"):
        run_build(spec, out, workers=1, progress=False)
    second = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert second.returncode != 0 and f"pid {first.pid}" in second.stderr and "Traceback" not in second.stderr
    assert first.wait(timeout=600) == 0, first.stderr.read()
    assert validate_build(out) == []
    datasets = set(pq.read_table(out / "episodes.parquet", columns=["dataset"]).column("dataset").to_pylist())
    report = (out / "report/index.html").read_text()
    assert datasets and all(name in report for name in datasets), "the report covers every dataset"


def test_the_lock_dies_with_its_holder(tmp_path: Path):
    code = (
        "import sys, time; from dags.lock import BuildLock\n"
        "with BuildLock(sys.argv[1]):\n    print('held', flush=True); time.sleep(600)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(BuildLocked):
        BuildLock(tmp_path).__enter__()
    os.killpg(holder.pid, signal.SIGKILL)
    holder.wait()
    with BuildLock(tmp_path):  # the kernel released it: no stale lock
        assert (tmp_path / ".lock").read_text().strip() == str(os.getpid())
    assert (tmp_path / ".lock").read_text() == ""
