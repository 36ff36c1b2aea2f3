"""Seeded mutations of small valid logs (a ROS1 JPEG bag, a rosbag2 MCAP H.264 segment) read through
the ingest stage and the video stage directly: no exception escapes (every outcome is quarantine
rows), no file hangs (each runs in a forked child under a time limit), and no frame differs from
the unmodified control's frame of the same source stamp unless a quarantine row covers its tick
(for every mutation but bit flips, see CHECKED).

Mutations: byte flips, truncations, zeroed ranges and duplicated ranges at seeded offsets (past
the container's magic, so most of them reach the message layer)."""

from __future__ import annotations

import dataclasses
import hashlib
import multiprocessing
import shutil
import traceback
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, plan_logs, run_job
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.atomic import write_json_atomic

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
LOG_S = 6.0
TIME_LIMIT_S = 30.0  # one mutated file, ingest and video; a clean one takes about a second
KINDS = ("flip", "truncate", "zero", "duplicate")
# Mutations whose frames are compared with the control's. A flipped bit inside a JPEG's entropy data
# of a ROS1 bag (no checksum in the container or in JPEG) can decode cleanly to other pixels: no
# reader can tell, so flips are checked for crashes and hangs only.
CHECKED = ("truncate", "zero", "duplicate")


@dataclasses.dataclass(frozen=True)
class Control:
    path: Path  # a bag file, or a rosbag2 folder
    dataset: str
    robot: str
    calibration: Path

    @property
    def data_file(self) -> Path:
        """The file mutations go to (the .mcap of a rosbag2 folder)."""
        return next(self.path.glob("*.mcap")) if self.path.is_dir() else self.path


@pytest.fixture(scope="module")
def controls(tmp_path_factory) -> list[Control]:
    """A 6 s fleet segment (H.264, 320x180) and a 6 s SCAND Jackal bag."""
    out = tmp_path_factory.mktemp("fuzz_logs")
    (out / "truth").mkdir()
    (out / "calibration").mkdir()
    jobs = plan_logs(SampleDataConfig(out=out, seed=7, minutes=0.1, width=320, height=180))
    result = []
    threads = cv2.getNumThreads()
    for ds in ("scand_jackal", "fleet"):
        job = next(j for j in jobs if j.spec.dataset == ds)
        job = dataclasses.replace(job, spec=dataclasses.replace(job.spec, duration_s=LOG_S))
        cal = out / "calibration" / f"{job.spec.robot_instance}.json"
        write_json_atomic(job.calibration, cal)
        run_job(str(out), job, 90)
        result.append(Control(out / job.path, ds, job.spec.robot_instance, cal))
    cv2.setNumThreads(threads)  # rendering sets OpenCV to one thread for the whole process
    return result


def mutate(data: bytes, kind: str, rng: np.random.Generator) -> bytes:
    """One seeded mutation of ``data`` (offsets past the first 64 bytes: the container header)."""
    n = len(data)
    at = int(rng.integers(64, n - 1))
    size = int(rng.integers(1, min(8192, n - at) + 1))
    b = bytearray(data)
    if kind == "flip":
        for k in rng.integers(64, n, int(rng.integers(1, 9))):
            b[k] ^= 1 << int(rng.integers(0, 8))
    elif kind == "truncate":
        del b[at:]
    elif kind == "zero":
        b[at : at + size] = bytes(size)
    elif kind == "duplicate":
        b[at:at] = b[at : at + size]
    return bytes(b)


def run_log(control: Control, path: Path, out: Path) -> dict:
    """Ingest and video of one log: quarantine rows and frames by source stamp."""
    ref = SourceRef(path, path.name, control.dataset, control.robot, control.calibration)
    result = ingest_log(ref, DATASETS, EMBODIMENTS)
    rows = result.quarantine.to_pylist()
    episodes = sorted(result.timelines.items())
    video = undistort_log(
        path,
        DATASETS[control.dataset],
        episodes,
        calibration_path=control.calibration,
        view=None,
        out_dir=out,
        source=path.name,
    )
    rows += video.quarantine.to_pylist()
    frames = {}
    for ep, p in video.paths.items():
        for r in pq.read_table(p, columns=["t_ns", "frame_offset_ns", "jpeg"]).to_pylist():
            frames[r["t_ns"] + r["frame_offset_ns"]] = (r["t_ns"], hashlib.sha256(r["jpeg"]).hexdigest())
    return {"rows": [(r["reason"], r["t_start_ns"], r["t_end_ns"]) for r in rows], "frames": frames}


def _child(conn, control: Control, path: Path, out: Path) -> None:
    try:
        conn.send(("ok", run_log(control, path, out)))
    except BaseException:  # noqa: BLE001 - any escape is the finding
        conn.send(("crash", traceback.format_exc()))


def run_bounded(control: Control, path: Path, out: Path) -> tuple[str, object]:
    """run_log in a forked child: ('ok', result), ('crash', traceback) or ('hang', None)."""
    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, control, path, out))
    proc.start()
    child.close()
    if not parent.poll(TIME_LIMIT_S):
        proc.kill()
        proc.join()
        return "hang", None
    try:
        outcome = parent.recv()
    except EOFError:  # the child died without a word (a segfault, an abort)
        outcome = ("crash", f"child exited with {proc.exitcode}")
    proc.join()
    return outcome


def unexplained_frames(control: dict, mutated: dict) -> list[int]:
    """Stamps whose frame differs from the control's without a quarantine row over its tick."""
    spans = [(lo, hi) for _, lo, hi in mutated["rows"] if lo is not None and hi is not None]
    bad = []
    for stamp, (t_ns, digest) in mutated["frames"].items():
        if stamp in control["frames"] and control["frames"][stamp][1] != digest:
            if not any(lo <= t_ns <= hi for lo, hi in spans):
                bad.append(stamp)
    return bad


def fuzz(controls: list[Control], n: int, tmp: Path, seed: int) -> dict:
    """``n`` mutations spread over the controls and the kinds; returns counts and findings."""
    rng = np.random.default_rng(seed)
    clean = {c.path: run_log(c, c.path, tmp / f"clean_{c.dataset}") for c in controls}
    report = {"files": 0, "crashes": [], "hangs": [], "unexplained": []}
    for i in range(n):
        control, kind = controls[i % len(controls)], KINDS[(i // len(controls)) % len(KINDS)]
        case = tmp / f"case{i}"
        case.mkdir()
        if control.path.is_dir():
            path = case / control.path.name
            shutil.copytree(control.path, path)
            target = next(path.glob("*.mcap"))
        else:
            path = target = case / control.path.name
        target.write_bytes(mutate(control.data_file.read_bytes(), kind, rng))
        status, result = run_bounded(control, path, case / "out")
        report["files"] += 1
        label = f"{i}:{control.dataset}:{kind}"
        if status == "crash":
            report["crashes"].append(f"{label}\n{result}")
        elif status == "hang":
            report["hangs"].append(label)
        elif kind in CHECKED and (bad := unexplained_frames(clean[control.path], result)):
            report["unexplained"].append(f"{label}: {len(bad)} frame(s), first stamp {bad[0]}")
        shutil.rmtree(case)
    return report


def _check(report: dict) -> None:
    print(
        f"\nfuzz: {report['files']} files, {len(report['crashes'])} crashes, {len(report['hangs'])} hangs, "
        f"{len(report['unexplained'])} with unexplained frames"
    )
    assert report["crashes"] == [], "\n\n".join(report["crashes"])
    assert report["hangs"] == []
    assert report["unexplained"] == []


def test_fuzzed_logs_only_ever_give_quarantine_rows(controls, tmp_path: Path):
    report = fuzz(controls, 40, tmp_path, seed=1)
    _check(report)
    assert report["files"] == 40


@pytest.mark.slow
def test_fuzzed_logs_only_ever_give_quarantine_rows_many(controls, tmp_path: Path):
    report = fuzz(controls, 240, tmp_path, seed=2)
    _check(report)
    assert report["files"] == 240
