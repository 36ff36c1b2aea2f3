"""LeRobot export benchmark: the same build exported with 1 and with 2 worker processes.

``run_bench(quick=False) -> dict`` (``fleetdata bench export --json``), in a temporary folder:
makes a fleet-only sample set (320x180, 3 minutes of 20 Hz logs; 1 minute with ``quick``) and
builds it up to the anchors (untimed), then times :func:`export_lerobot` of every split with
``workers=1`` and ``workers=2``. The video files are closed at ``frames / video_files`` frames so
the small build has ``video_files`` of them (SideWalks-300 has about 1,080 at the default 18,000
frames a file): the jobs the pool spreads are the files. Reports ``export_2_vs_1_workers`` =
wall_2 / wall_1 (0.5 is perfect scaling), both walls, the file counts, and ``same_bytes``
(every file of the two exports equal).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from pathlib import Path

from fleetdata.bench.e2e import fleet_spec
from fleetdata.dags.runner import run_build
from fleetdata.pipeline.export.lerobot import Limits, export_lerobot
from fleetdata.pipeline.export.lerobot_source import read_run_extents, select_episodes
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate


def _digest(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in root.rglob("*")
        if p.is_file()
    }


def run_bench(quick: bool = False, minutes: float | None = None, video_files: int = 8) -> dict:
    """Run the benchmark (see the module docstring); one JSON-serialisable dict."""
    minutes = minutes or (1.0 if quick else 3.0)
    with tempfile.TemporaryDirectory(prefix="fleetdata-bench-export-") as tmp_name:
        tmp = Path(tmp_name)
        generate(
            SampleDataConfig(out=tmp / "data", minutes=minutes, width=320, height=180, datasets=("fleet",)),
            progress=False,
        )
        spec = fleet_spec(tmp / "data", tmp / "spec.yaml", "bench-export")
        report = run_build(spec, tmp / "build", workers=2, progress=False, processes=False, until="anchors")
        if report.failed:
            raise RuntimeError("the benchmark's build failed")
        episodes = select_episodes(tmp / "build", "all")
        frames = sum(n for e in episodes for _, n in read_run_extents(tmp / "build", e))
        limits = Limits(video_file_frames=max(1, frames // video_files))
        walls_s, digests, summary = {}, {}, {}
        for workers in (1, 2):
            out = tmp / f"lerobot-{workers}"
            start = time.perf_counter()
            summary = export_lerobot(tmp / "build", out, split="all", workers=workers, limits=limits)
            walls_s[workers] = time.perf_counter() - start
            digests[workers] = _digest(out)
        mp4s = [name for name in digests[1] if name.endswith(".mp4")]
    return {
        "export_2_vs_1_workers": walls_s[2] / walls_s[1],
        "wall_1_worker_s": walls_s[1],
        "wall_2_workers_s": walls_s[2],
        "same_bytes": digests[1] == digests[2],
        "frames": summary["frames"],
        "episodes": summary["episodes"],
        "video_files": len(mp4s),
        "video_file_frames": limits.video_file_frames,
        "frames_per_s_1_worker": summary["frames"] / walls_s[1],
        "cpus": os.cpu_count(),
    }
