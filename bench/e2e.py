"""End-to-end benchmark: the whole build's wall time against decoding its video alone, in one run.

``run_bench(quick=False) -> dict`` (``fleetdata bench e2e --json``), in a temporary folder:

1. makes a fleet-only sample set at 1920x1080 (``sample-data --only fleet``: 5 minutes of 20 Hz
   H.264 fisheye video in 30 s segments, 1 minute with ``quick``), untimed;
2. ``decode_s``: every fleet log's video packets, read into memory untimed, decoded in this process
   with the video stage's decoder settings (PyAV h264, single-threaded: the stage adds no decoder
   threads, only one helper thread for the remap and JPEG), frames left in the decoder's YUV;
   timed once before and once after the build, the faster run counts (which makes the ratio
   harder to meet, not easier);
3. ``build_s``: :func:`fleetdata.dags.runner.run_build` of a spec naming those logs, product ``pretrain``, on
   a LocalCluster with one worker per core, from the call to its return: cluster start, every
   stage (ingest, video, labels, ..., shards in both formats, preferences, report) and the manifest.

Reports ``build_vs_decode`` = build_s / decode_s (the build's cost over the one thing it cannot
skip); ``build_vs_decode_bracketed``, the build over the mean of the decode runs before and after it
(a machine whose speed drifts during the run moves both sides alike; the faster run alone sits a
few per cent low on a noisy machine, where one build is held to the best of two decodes); and
``hours_per_core_hour`` = hours of 20 Hz video written as frames / (build hours x cores),
with the per-stage task seconds of the build (summed, ``stage_task_s``; the longest task,
``stage_max_task_s``; the task count, ``stage_tasks``) and its phases (``BuildReport.timings``).

``run_sizes((A, B))`` (``fleetdata bench e2e --sizes A,B --json``) runs it at each size in minutes
and returns the runs side by side: ``bench plan --measured`` fits each stage's fixed and per-hour
seconds from them.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import yaml

from fleetdata.bench.video import HEIGHT, VIDEO_TOPIC, WIDTH, decode_all, read_packets
from fleetdata.dags.runner import run_build
from fleetdata.dags.tasks import TaskResult
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate

RATE_HZ = 20.0


def _decode_s(logs: list[Path]) -> tuple[float, int]:
    """(wall seconds, frames) to decode every log's packets, one decoder per log, in order."""
    packets = [read_packets(log, VIDEO_TOPIC) for log in logs]
    start = time.perf_counter()
    frames = sum(decode_all(p, lambda frame: None) for p in packets)
    return time.perf_counter() - start, frames


def stage_seconds(results: list[TaskResult]) -> tuple[dict[str, float], dict[str, float], dict[str, int]]:
    """Per stage of a build's task results: (summed task seconds, the longest single task's
    seconds, the number of tasks), keyed by stage name in the order the stages first appear."""
    total_s: dict[str, float] = {}
    longest_s: dict[str, float] = {}
    tasks: dict[str, int] = {}
    for r in results:
        total_s[r.stage] = total_s.get(r.stage, 0.0) + r.seconds
        longest_s[r.stage] = max(longest_s.get(r.stage, 0.0), r.seconds)
        tasks[r.stage] = tasks.get(r.stage, 0) + 1
    return total_s, longest_s, tasks


def fleet_spec(root: Path, path: Path, name: str = "bench-e2e", extra_sources: tuple[dict, ...] = ()) -> Path:
    """Write ``path``: a build spec named ``name`` of the fleet logs under ``root`` (the demo
    spec's fleet source) and ``extra_sources``; returns ``path``."""
    spec = {
        "name": name,
        "sources": [
            {
                "dataset": "fleet",
                "root": str(root),
                "glob": "fleet/*/*",
                "robot_instance": "{parent}",
                "calibration": "calibration/{robot_instance}.json",
            },
            *extra_sources,
        ],
        "params": {"split": {"seed": 0, "val": 0.1, "test": 0.1, "eval": 0.1}},
    }
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def run_bench(
    quick: bool = False, progress: bool = False, minutes: float | None = None, size: tuple[int, int] = (WIDTH, HEIGHT)
) -> dict:
    """Run the benchmark (see the module docstring); returns one JSON-serialisable dict.
    ``minutes`` and ``size`` (width, height) override the video's length and size (tests)."""
    minutes = minutes or (1.0 if quick else 5.0)
    with tempfile.TemporaryDirectory(prefix="fleetdata-bench-e2e-") as tmp_name:
        tmp = Path(tmp_name)
        generate(
            SampleDataConfig(out=tmp / "data", minutes=minutes, width=size[0], height=size[1], datasets=("fleet",)),
            progress=progress,
        )
        logs = sorted(p for p in (tmp / "data" / "fleet").glob("*/*") if p.is_dir())
        spec = fleet_spec(tmp / "data", tmp / "spec.yaml")
        decode_before, frames_in = _decode_s(logs)
        start = time.perf_counter()
        report = run_build(spec, tmp / "build", progress=progress)
        build_s = time.perf_counter() - start
        decode_after, _ = _decode_s(logs)
        if report.failed:
            raise RuntimeError(f"the benchmark build failed: {report.failed[0].stage}: {report.failed[0].error}")
        frames_out = sum(pq.read_metadata(p).num_rows for p in (tmp / "build" / "frames").glob("*.parquet"))
    decode_s = min(decode_before, decode_after)
    stage_s, stage_max_s, stage_tasks = stage_seconds(report.results)
    cores = os.cpu_count() or 1
    video_h = frames_out / RATE_HZ / 3600
    return {
        "build_s": round(build_s, 2),
        "decode_s": round(decode_s, 2),
        "build_vs_decode": round(build_s / decode_s, 3),
        "build_vs_decode_bracketed": round(build_s / ((decode_before + decode_after) / 2), 3),
        "hours_per_core_hour": round(video_h / (build_s / 3600 * cores), 3),
        "decode_runs_s": [round(decode_before, 2), round(decode_after, 2)],
        "decode_fps": round(frames_in / decode_s, 1),
        "build_fps": round(frames_out / build_s, 1),
        "stage_task_s": {k: round(v, 2) for k, v in stage_s.items()},
        "stage_max_task_s": {k: round(v, 2) for k, v in stage_max_s.items()},
        "stage_tasks": stage_tasks,
        "build_timings": report.timings,  # cluster start, fingerprint, graph, submit, run, manifest (s)
        "data": {
            "logs": len(logs),
            "video_minutes": minutes,
            "frames_in": frames_in,
            "frames_built": frames_out,
            "size": list(size),
            "rate_hz": RATE_HZ,
        },
        "notes": {
            "decode": "PyAV h264 single-threaded (the video stage's decoder settings; the stage remaps and "
            "encodes on one helper thread); packets in memory; one process; faster of a run before and a run "
            "after the build",
            "build": "run_build, product pretrain, LocalCluster one worker per core, cluster start to "
            "manifest; sample generation not timed",
        },
        "cpu_count": cores,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }


def parse_sizes(text: str) -> tuple[float, ...]:
    """The minutes of ``--sizes A,B``: two or more distinct positive numbers, sorted ascending.
    Raises ValueError naming what is wrong."""
    try:
        sizes = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"--sizes {text!r}: expected comma-separated minutes, e.g. 1,4") from None
    if len(sizes) < 2 or len(set(sizes)) != len(sizes) or min(sizes) <= 0:
        raise ValueError(f"--sizes {text!r}: expected two or more distinct positive minutes, e.g. 1,4")
    return tuple(sorted(sizes))


def run_sizes(
    sizes_minutes: tuple[float, ...], progress: bool = False, size: tuple[int, int] = (WIDTH, HEIGHT)
) -> dict:
    """:func:`run_bench` once per sample size (minutes of video), smallest first, one after another
    in this process: ``{"sizes_minutes": [...], "runs": [each run's dict]}``, the input ``bench plan
    --measured`` fits fixed and per-hour costs per stage from. Sizes up to
    0.67 minutes make the same data (the generator's shortest set: two 20 s segments)."""
    runs = [run_bench(progress=progress, minutes=m, size=size) for m in sizes_minutes]
    return {
        "sizes_minutes": list(sizes_minutes),
        "runs": runs,
        "cpu_count": os.cpu_count() or 1,
        "notes": {"runs": "one bench e2e per size, smallest first, each in its own temporary folder"},
    }
