"""Benchmark: the report at SideWalks-300's 48,508 segments, from per-source partials.

``run_report_merge(segments=48_508, ...) -> dict`` writes, untimed, into a temporary build folder
an ``episodes.parquet`` and one synthetic report partial per segment
(:mod:`fleetdata.pipeline.report.partials`), each of a real partial's size: one ~22 s segment
(``ticks`` 20 Hz ticks) of one episode, ``robots`` robots over ``datasets`` registry datasets,
dense motion histograms and a fine frame-offset sketch from synthetic values, one intervention and
one deployment day, and the candidates: :data:`~fleetdata.pipeline.report.partials.FAN_CANDIDATES`
trajectories and :data:`~fleetdata.pipeline.report.partials.FRAME_CANDIDATES` JPEG frames of
``jpeg_bytes`` each. It then times, side by side on the same files: ``merge_s`` (reading and
merging every partial, :func:`~fleetdata.pipeline.report.partials.merge_files`) and ``report_s``
(:func:`~fleetdata.pipeline.report.stage.build_report` from that merged partial: every section's
tables and plots, the page); ``total_s`` is what the report task costs (merge + report). Returns
JSON-ready numbers: seconds, per-source cost, partial bytes, and ``draw_share`` (the share of
the total that is tables, plots and page rather than the merge). ``write_s`` and ``cleanup_s`` are
the benchmark's own (writing and deleting ~6.5 GB of partials at full size): on a small disk they
take as long as the report.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.pipeline.report import data as rd
from fleetdata.pipeline.report import partials as rpt
from fleetdata.pipeline.report.stage import build_report
from fleetdata.schemas import layout
from fleetdata.schemas.interventions import TAKEOVER
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.tables import HORIZON_WAYPOINTS, TICK_HZ


def _jpeg(n_bytes: int, rng: np.random.Generator) -> bytes:
    """A 352x128 JPEG of at most about ``n_bytes``: a noisy gradient at the highest quality that fits."""
    img = np.clip(np.linspace(0, 255, 352)[None, :, None] + rng.normal(0, 12, (128, 352, 3)), 0, 255).astype(np.uint8)
    for quality in range(95, 20, -1):
        jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()
        if len(jpeg) <= n_bytes:
            break
    return jpeg


def _stats(episode_id: str, dataset_id: int, ticks: int, rng: np.random.Generator) -> dict:
    """A realistic source's stats document (the structure source_partial writes)."""
    speed = rng.normal(1.2, 0.4, ticks)
    yaw = rng.normal(0, 0.3, ticks)
    path = rng.normal(4.5, 1.5, ticks)
    curvature = rng.normal(0, 0.2, ticks)
    offset_ns = rng.integers(0, 2_000_000, ticks)
    rms = rng.normal(0.3, 0.05, ticks)
    hist = {
        "speed_mps": rpt._hist(speed, rd.HISTOGRAMS["speed_mps"]),
        "yaw_rate_radps": rpt._hist(yaw, rd.HISTOGRAMS["yaw_rate_radps"]),
        "path_length_4s_m": rpt._hist(path, rd.HISTOGRAMS["path_length_4s_m"]),
        "curvature_radpm": rpt._hist(curvature, rd.HISTOGRAMS["curvature_radpm"]),
        "frame_offset_ms": rpt._hist(offset_ns / 1e6, rd.SYNC_HISTOGRAMS["frame_offset_ms"]),
        "goal_fit_rms_m": rpt._hist(rms, rd.SYNC_HISTOGRAMS["goal_fit_rms_m"]),
    }
    values = {"speed_mps": speed, "yaw_rate_radps": yaw, "path_length_4s_m": path, "curvature_radpm": curvature,
              "frame_offset_ms": offset_ns / 1e6, "goal_fit_rms_m": rms}  # fmt: skip
    counts = dict.fromkeys(rpt.COUNTS, 0) | {"samples": ticks - 90, "valid_ticks": ticks, "stopped_ticks": 20}
    counts |= {"stationary": 15, "reversing": 2, "near_intervention": 40, "clipped": 3, "gps_goals": ticks - 90}
    start = int(rng.integers(50, ticks - 100))
    t0_ns = 1_700_000_000_000_000_000 + int(rng.integers(0, 30 * 86_400)) * 1_000_000_000
    day = time.strftime("%Y-%m-%d", time.gmtime(t0_ns // 1_000_000_000))
    return {
        "version": rpt.STAGE_VERSION,
        "min_takeover_s": 1.0,
        "inputs": {"timeline": True, "samples": True, "frames": True},
        "episodes": [[episode_id, ticks, ticks - 90]],
        "datasets": {
            str(dataset_id): {
                "hist": hist,
                "moments": {q: rpt._moments(v) for q, v in values.items()},
                "sketch": {
                    "frame_offset_ms": rpt._sketch(offset_ns // rpt.FRAME_OFFSET_SKETCH_NS),
                    "goal_fit_rms_m": rpt._sketch(np.floor(rms / rpt.SKETCH_WIDTHS["goal_fit_rms_m"])),
                },
                "counts": counts,
                "anchor_ids": rpt._sketch(rng.integers(0, 64, ticks - 90)),
                "views": [["view-bench", 352, 128, ticks]],
            }
        },
        "spans": [[episode_id, start, start + 60, TAKEOVER]],
        "days": [[episode_id, day, 25_000_000, 1_500_000, 0, 0, ticks, 1, 61, 0]],
        "pair_views": [],
    }


def _candidates(episode_id: str, dataset_id: int, ticks: int, jpeg: bytes, rng: np.random.Generator) -> pa.Table:
    n_fan, n_frame = rpt.FAN_CANDIDATES, rpt.FRAME_CANDIDATES
    traj = rng.normal(0, 1, (n_fan + n_frame, HORIZON_WAYPOINTS * 3)).astype(np.float32)
    fan_ticks = np.sort(rng.choice(ticks, n_fan, replace=False))
    frame_ticks = np.sort(rng.choice(ticks, n_frame, replace=False))
    rows = {
        "dataset_id": pa.array([dataset_id] * (n_fan + n_frame), pa.int16()),
        "role": pa.array(["fan"] * n_fan + ["frame"] * n_frame),
        "hash": pa.array(
            np.concatenate(
                [
                    rpt.tick_hashes(rpt.FAN_SEED, episode_id, fan_ticks),
                    rpt.tick_hashes(rpt.FRAME_SEED, episode_id, frame_ticks),
                ]
            ),
            pa.uint64(),
        ),  # fmt: skip
        "episode_id": pa.array([episode_id] * (n_fan + n_frame)),
        "tick": pa.array(np.concatenate([fan_ticks, frame_ticks]), pa.int32()),
        "traj_m": pa.FixedSizeListArray.from_arrays(pa.array(traj.ravel()), HORIZON_WAYPOINTS * 3),
        "jpeg": pa.array([None] * n_fan + [jpeg] * n_frame, pa.binary()),
        "width": pa.array([None] * n_fan + [352] * n_frame, pa.int16()),
        "height": pa.array([None] * n_fan + [128] * n_frame, pa.int16()),
        "view": pa.nulls(n_fan + n_frame, pa.string()),
    }
    return rpt._conform(pa.table(rows))


TEMPLATES = 64  # distinct synthetic partials; each segment's is one of them with its own id and hashes
PLACEHOLDER = "f" * 16  # an episode id of the same length as the segments' (same bytes length)


class _Template:
    """A synthetic partial's bytes and where its hashes sit in them, so a segment's copy gets its own
    episode id and its own hashes (the template's XOR a mask), patched in place."""

    def __init__(self, dataset, blob: bytes, candidates: pa.Table):
        self.dataset, self.blob = dataset, blob
        self.hashes = candidates.column("hash").to_numpy()
        self.hash_at = blob.index(self.hashes.astype("<u8").tobytes())

    def for_segment(self, episode_id: bytes, mask: np.uint64) -> bytes:
        out = bytearray(self.blob.replace(PLACEHOLDER.encode(), episode_id))
        hashes = self.hashes ^ mask
        out[self.hash_at : self.hash_at + 8 * len(hashes)] = hashes.astype("<u8").tobytes()
        return bytes(out)


def write_synthetic_build(
    root: Path, segments: int, robots: int, datasets: int, ticks: int, jpeg_bytes: int, seed: int
) -> list[str]:
    """``episodes.parquet`` and one partial per segment under ``root``; returns the partials' paths.
    A segment's partial is one of :data:`TEMPLATES` synthetic ones (statistics, hashes, trajectories)
    with the segment's episode id written in (ids are of one length, so bytes swap in place)."""
    rng = np.random.default_rng(seed)
    registry = packaged_registry()
    chosen = sorted(registry.datasets.values(), key=lambda d: d.id)[:datasets]
    jpeg = _jpeg(jpeg_bytes, rng)
    templates = []
    for t in range(TEMPLATES):
        ds = chosen[t % len(chosen)]
        part = rpt.Partial(_stats(PLACEHOLDER, ds.id, ticks, rng), _candidates(f"{t:016x}", ds.id, ticks, jpeg, rng))
        cands = part.candidates.set_column(3, "episode_id", pa.array([PLACEHOLDER] * part.candidates.num_rows))
        templates.append(_Template(ds, rpt.partial_bytes(rpt.Partial(part.stats, cands)), cands))
    episodes, paths, blobs = [], [], []
    (root / layout.REPORT_PART).parent.mkdir(parents=True, exist_ok=True)
    for i in range(segments):
        ds = templates[i % TEMPLATES].dataset
        robot = f"robot-{i % robots:03d}"
        source = f"{robot}/segment_{i:06d}.mcap"
        episode_id = f"{i:016x}"
        episodes.append(
            {"episode_id": episode_id, "dataset": ds.name, "dataset_id": ds.id,
             "embodiment_id": registry.embodiments[ds.embodiment].id, "robot_instance": robot, "source": source,
             "split": "train", "duration_s": ticks / TICK_HZ, "n_ticks": ticks, "has_control_mode": ds.name == "fleet"}
        )  # fmt: skip
        paths.append(rpt.partial_path(ds.name, source))
        blobs.append((templates[i % TEMPLATES], episode_id.encode()))

    masks = rng.integers(0, 2**63, segments, dtype=np.int64).astype(np.uint64) * np.uint64(2) + np.uint64(1)

    def write(i: int) -> None:  # file writes release the GIL: a few threads overlap them
        template, episode_id = blobs[i]
        (root / paths[i]).write_bytes(template.for_segment(episode_id, masks[i]))

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(write, range(segments)))
    table = pa.Table.from_pylist(episodes)
    table = table.set_column(2, "dataset_id", table.column("dataset_id").cast(pa.int16()))
    pq.write_table(table, root / "episodes.parquet")
    return paths


def run_report_merge(
    segments: int = 48_508,
    robots: int = 281,
    datasets: int = 11,
    ticks: int = 440,
    jpeg_bytes: int = 6_700,
    seed: int = 0,
) -> dict:
    """Write the synthetic partials (untimed), then time the merge alone and the whole report over
    them (module docstring). ``jpeg_bytes``: the candidates' JPEG size (the demo build's frames
    average about 6.7 kB)."""
    tmp = Path(tempfile.mkdtemp(prefix="fleetdata-bench-report-"))
    try:
        root = tmp / "build"
        root.mkdir()
        start = time.perf_counter()
        paths = write_synthetic_build(root, segments, robots, datasets, ticks, jpeg_bytes, seed)
        write_s = time.perf_counter() - start
        part_bytes = [(root / p).stat().st_size for p in paths]
        start = time.perf_counter()
        merged = rpt.merge_files([root / p for p in paths])
        merge_s = time.perf_counter() - start
        assert merged is not None  # None only for no files; the synthetic build has one per segment
        start = time.perf_counter()
        summary = build_report(root, manifest={"build": "bench", "product": "pretrain"}, merged=merged)
        report_s = time.perf_counter() - start
        episodes = len(merged.stats["episodes"])
    finally:
        start = time.perf_counter()
        shutil.rmtree(tmp, ignore_errors=True)
        cleanup_s = time.perf_counter() - start
    return {
        "segments": segments,
        "robots": robots,
        "datasets": datasets,
        "ticks_per_segment": ticks,
        "frames_represented": segments * ticks,
        "episodes_merged": episodes,
        "sections": len(summary["sections"]),
        "write_s": round(write_s, 3),  # the bench's own: writing the synthetic partials, untimed in total_s
        "cleanup_s": round(cleanup_s, 3),  # and deleting them
        "merge_s": round(merge_s, 3),
        "report_s": round(report_s, 3),
        "total_s": round(merge_s + report_s, 3),
        "merge_ms_per_source": round(1e3 * merge_s / segments, 4),
        "total_ms_per_source": round(1e3 * (merge_s + report_s) / segments, 4),
        "draw_share": round(report_s / (merge_s + report_s), 3),
        "partial_bytes_mean": int(np.mean(part_bytes)),
        "partial_bytes_total": int(np.sum(part_bytes)),
        "jpeg_bytes": jpeg_bytes,
    }


if __name__ == "__main__":
    import sys

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 48_508
    print(json.dumps(run_report_merge(segments=n), indent=1))
