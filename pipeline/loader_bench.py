"""Loader benchmark: samples/s of our shard stream against GNM-style and LeRobot-style loaders on
the same data, in one run, through the same ``torch.utils.data.DataLoader`` settings (workers,
batch size, default collate). ``fleetdata bench loader --json`` prints :func:`run_bench`'s dict.

Data: ``build_dir``'s ``frames/`` and ``samples/`` (train split), or, when none is given, a
synthetic set (:mod:`pipeline.shards_synthetic`) in a temporary folder. From it, in a temporary
folder: our shards (both formats), one JPEG per frame (GNM) and one MP4 per episode (LeRobot).
Throughput is measured in steady state: the first ``2 * workers`` batches (worker start, pipeline
fill) are not timed. Every loader visits samples in a shuffled order.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from torch.utils.data import DataLoader

from loaders.baselines import (GnmStyleDataset, LeRobotStyleDataset, complete_targets, read_tables, write_gnm_layout,
                               write_lerobot_layout)
from loaders.config import StreamConfig
from loaders.resume import ResumableLoader
from loaders.stream import ShardStream
from pipeline.shards import write_shards
from pipeline.shards_synthetic import synthetic_episodes, write_synthetic


@dataclass(frozen=True)
class BenchConfig:
    episodes: int = 8  # synthetic data only
    ticks: int = 600  # per synthetic episode (30 s)
    workers: int = 2
    batch_size: int = 32
    ours_samples: int = 3072  # timed samples per loader
    baseline_samples: int = 768
    chunk_targets: int = 32
    seed: int = 0


QUICK = BenchConfig(episodes=3, ticks=300, ours_samples=512, baseline_samples=192)


def _throughput(batches: Iterable[dict], n_samples: int, warmup: int) -> tuple[float, int]:
    """(samples/s, samples timed) over ``batches`` after ``warmup`` untimed batches."""
    seen, start, it = 0, None, iter(batches)
    for k, batch in enumerate(it):
        if k == warmup:
            start, seen = time.perf_counter(), 0
        seen += len(batch["tick"])
        if start is not None and seen >= n_samples:
            break
    if start is None:
        raise ValueError(f"only {k + 1} batches: too little data for {warmup} warm-up batches")
    return seen / (time.perf_counter() - start), seen


def _epochs(loader: ResumableLoader) -> Iterable[dict]:
    while True:
        yield from loader


def _map_loader(ds, cfg: BenchConfig) -> Iterable[dict]:
    g = torch.Generator().manual_seed(cfg.seed)
    while True:
        yield from DataLoader(ds, batch_size=cfg.batch_size, shuffle=True, num_workers=cfg.workers, generator=g)


def run_bench(build_dir: str | Path | None = None, quick: bool = False, cfg: BenchConfig | None = None) -> dict:
    """Samples/s of ours (WebDataset and Parquet shards), GNM-style and LeRobot-style, and ratios."""
    cfg = cfg or (QUICK if quick else BenchConfig())
    with tempfile.TemporaryDirectory(prefix="fleetdata-loader-bench-") as tmp:
        tmp = Path(tmp)
        if build_dir is None:
            src = write_synthetic(tmp / "src", synthetic_episodes(cfg.episodes, cfg.ticks, cfg.seed), cfg.seed)
        else:
            src = Path(build_dir)
        frames = read_tables(src / "frames")
        samples = [t.filter(pa.compute.equal(t.column("split"), "train")) for t in read_tables(src / "samples").values()]
        report = write_shards(frames, samples, tmp / "shards", "train", chunk_targets=cfg.chunk_targets)
        kept = pa.concat_tables([complete_targets(frames[t.column("episode_id")[0].as_py()], t)
                                 for t in samples if t.num_rows and t.column("episode_id")[0].as_py() in frames])
        write_gnm_layout(frames, tmp / "gnm")
        write_lerobot_layout(frames, tmp / "lerobot")

        warmup = 2 * max(cfg.workers, 1)
        results = {}
        for fmt in ("wds", "parquet"):
            stream = ShardStream(str(tmp / "shards"), "train", fmt=fmt, config=StreamConfig(seed=cfg.seed))
            loader = ResumableLoader(stream, cfg.batch_size, num_workers=cfg.workers)
            results[fmt] = _throughput(_epochs(loader), cfg.ours_samples, warmup)
        results["gnm"] = _throughput(_map_loader(GnmStyleDataset(tmp / "gnm", kept), cfg),
                                     cfg.baseline_samples, warmup)
        results["lerobot"] = _throughput(_map_loader(LeRobotStyleDataset(tmp / "lerobot", kept), cfg),
                                         cfg.baseline_samples, warmup)
        n_frames = sum(t.num_rows for t in frames.values())
        jpeg_bytes = sum(sum(map(len, t.column("jpeg").to_pylist())) for t in frames.values())

    ours, gnm, lerobot = results["wds"][0], results["gnm"][0], results["lerobot"][0]
    return {
        "ours_sps": round(ours, 1), "ours_parquet_sps": round(results["parquet"][0], 1),
        "gnm_sps": round(gnm, 1), "lerobot_sps": round(lerobot, 1),
        "ours_vs_gnm": round(ours / gnm, 2), "ours_vs_lerobot": round(ours / lerobot, 2),
        "timed_samples": {k: v[1] for k, v in results.items()},
        "data": {"source": str(build_dir) if build_dir else "synthetic", "episodes": len(frames), "frames": n_frames,
                 "samples": report.n_samples, "chunks": report.n_chunks, "jpeg_mean_bytes": round(jpeg_bytes / n_frames),
                 "frame_decodes_per_sample": {"ours": round(
                     (report.n_samples + 10 * report.n_chunks) / max(report.n_samples, 1), 3),
                     "gnm": 11, "lerobot": "11-12 (GOP 2)"}},
        "config": asdict(cfg), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "numpy": np.__version__,
    }
