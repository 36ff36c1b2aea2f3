"""Loader benchmark: samples/s of our shard stream against GNM-style and LeRobot-style loaders on
the same data, in one run, through the same ``torch.utils.data.DataLoader`` settings (workers,
batch size). ``fleetdata bench loader --json`` prints :func:`run_bench`'s dict.

Data: ``build_dir``'s ``frames/`` and ``samples/`` (train split), or, when none is given, a
synthetic set (:mod:`fleetdata.pipeline.sample_data.synthetic_shards`) in a temporary folder. From it, in a temporary
folder: our shards (both formats), one JPEG per frame (GNM) and one MP4 per episode (LeRobot).

Loaders: ``ours`` is :class:`fleetdata.loaders.ResumableLoader` as shipped (WebDataset shards, default
transport, which on the CPU cuts the windows in the workers: :mod:`fleetdata.loaders.batches`);
``ours_parquet`` the same over Parquet; ``ours_chunks`` with the accelerator transport (decoded
chunks cross once, windows cut in the trainer: :mod:`fleetdata.loaders.packed`; here the trainer is the
CPU, so it does the copying) and ``ours_samples`` with default collation of samples, for
reference; ``gnm`` and ``lerobot`` are :mod:`fleetdata.bench.loader_baselines` through a shuffling DataLoader
with default collation. JPEG decoding: ours uses simplejpeg into reused buffers, the GNM-style
loader cv2.imdecode (faster than the PIL path GNM itself takes); LeRobot-style decodes H.264
with PyAV. Every loader visits samples in a shuffled order, and every
byte of every batch's ``obs`` [B, 11, 3, 128, 352] is read once in the training process (the
stand-in for the host-to-device copy, which reads host memory once), so each loader pays for
bringing its pixels into the trainer.

Measures: samples per second of wall time (``*_sps``, the headline ratios) and samples per CPU
second of the training process plus its workers (``samples_per_cpu_s``), which depends less on
what else the machine runs. Ours is timed over whole epochs from the first request (worker
start-up, pool fill and drain included); the baselines, whose cost per sample is the same
throughout, in steady state after ``2 * workers`` untimed batches.
Loaders take turns for ``rounds`` rounds (ceiling, ours, gnm, lerobot, then ours' other
transports and formats); ``*_sps`` are the median rounds, and each ratio ``ours_vs_X`` is the
median over rounds of ours' rate over X's in the same round (on a shared machine the load
changes between rounds more than between two neighbouring runs). The training process runs
torch on one thread during the runs (the workers own the cores), for every loader alike.

Ceiling (``ceiling_sps``, and ``ours_vs_ceiling``, per round ours over ceiling): the work ours is
required to do and nothing else, with no loader around it. Same shards and chunks, same samples
in the same order (each worker slot's epoch-0 plan, :meth:`fleetdata.loaders.ShardStream.plan`,
so the same shuffle and pool of ``buffer_chunks``), same number of processes (``workers``, or the
calling process when 0) and batch size. Before the clock starts, and untimed, the parent reads
every chunk's JPEGs from the shards into memory and works out, per batch, which chunks are first
used in it, which preallocated decode buffer each goes into (a buffer is reused from the batch
after its chunk's last use) and where each sample's 11 frames lie in those buffers. Timed, from
starting the processes (the default multiprocessing start, as DataLoader's) to the last one
ending: each process, per batch of its plan, decodes the chunks first used in it with
simplejpeg straight into their buffers (each frame once per chunk, as ours), copies every
sample's window into one preallocated ``[B, 11, 128, 352, 3]`` batch buffer with a single gather
(``np.take``), and reads every byte of it once (:func:`read_every_byte`). No bytes cross
processes: the read the training process gives each batch is done by the worker that filled it,
so the ceiling pays the read but no transport (no shared memory, pickling, queues or
collation), nor labels, checksums, tar parsing or planning: an upper bound for any loader.
"""

from __future__ import annotations

import gc
import multiprocessing
import os
import resource
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import simplejpeg
import torch
from torch.utils.data import DataLoader

from fleetdata.bench.loader_baselines import (
    GnmStyleDataset,
    LeRobotStyleDataset,
    complete_targets,
    read_tables,
    write_gnm_layout,
    write_lerobot_layout,
)
from fleetdata.loaders.chunks import ChunkReader, newest_frame
from fleetdata.loaders.config import StreamConfig
from fleetdata.loaders.resume import ResumableLoader
from fleetdata.loaders.stream import ShardStream
from fleetdata.pipeline.sample_data.synthetic_shards import synthetic_episodes, write_synthetic
from fleetdata.pipeline.shards.stage import ShardConfig, write_shards
from fleetdata.schemas.shard_format import context_slice
from fleetdata.schemas.tables import CONTEXT_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH


@dataclass(frozen=True)
class BenchConfig:
    episodes: int = 24  # synthetic data only: 12 minutes, so each worker's epoch is several pools (16 chunks) long
    ticks: int = 600  # per synthetic episode (30 s)
    workers: int = 2
    batch_size: int = 32
    rounds: int = 5  # loaders take turns, each round; the median round counts (the machine's load varies)
    baseline_samples: int = 512  # timed per baseline and round (ours: a whole epoch)
    chunk_targets: int = ShardConfig.chunk_targets
    seed: int = 0


QUICK = BenchConfig(episodes=3, ticks=300, rounds=1, baseline_samples=128)


def _cpu_seconds() -> float | None:
    """CPU time of this process and its children (the DataLoader workers): finished ones from
    ``getrusage``, running ones from /proc; None where there is no /proc. Unlike wall time it
    does not depend on what else the machine runs."""
    if not Path("/proc/self/stat").exists():
        return None
    done = resource.getrusage(resource.RUSAGE_CHILDREN)
    total, me, tick = time.process_time() + done.ru_utime + done.ru_stime, os.getpid(), os.sysconf("SC_CLK_TCK")
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        if int(fields[1]) == me:
            total += (int(fields[11]) + int(fields[12])) / tick  # utime + stime
    return total


def read_every_byte(t: torch.Tensor) -> torch.Tensor:
    """Read each byte of a dense tensor once, in memory order whatever its strides (a host-to-device
    copy reads memory the same way; ``reshape`` of a channels-last tensor would copy it first)."""
    strides = t.stride()
    dense = t.permute(*sorted(range(t.dim()), key=lambda d: -strides[d]))
    return dense.reshape(-1).view(torch.int64).sum()


def _throughput(batches: Iterable[dict], n_samples: int | None, warmup: int) -> tuple[float, float | None]:
    """(samples per second of wall time, samples per CPU second of the loader's processes).

    ``warmup`` > 0: a steady-state window of ``n_samples`` after ``warmup`` untimed batches.
    ``warmup`` = 0: everything from the first request to the end of ``batches`` (start-up
    included). Every byte of each batch's ``obs`` is read once in the training process, as the
    copy to the GPU would: every loader pays for bringing its pixels into the trainer."""
    gc.collect()  # the previous loader's workers are gone (and counted) before this one is timed
    seen = 0
    start, cpu = (time.perf_counter(), _cpu_seconds()) if warmup == 0 else (None, None)
    for k, batch in enumerate(batches):
        obs = batch["obs"]
        read_every_byte(obs)  # as a host-to-device copy would
        if warmup and k == warmup:
            start, cpu, seen = time.perf_counter(), _cpu_seconds(), 0
        seen += len(obs)
        if start is not None and n_samples is not None and seen >= n_samples:
            break
    else:
        if n_samples is not None or start is None:
            raise ValueError("the loader ended before the timed samples")
    assert start is not None  # set before the loop or at warm-up (else the loop raised)
    wall, cpu_end = time.perf_counter() - start, _cpu_seconds()
    return seen / wall, (seen / (cpu_end - cpu) if cpu is not None and cpu_end is not None and cpu_end > cpu else None)


@dataclass(frozen=True, eq=False)
class CeilingShare:
    """One ceiling process's work (module docstring), everything worked out before timing:
    ``batches`` in plan order, each (decodes: (decode buffer, the chunk's JPEGs) of the chunks
    first used in it; gather: int64 [n * 11], each sample's context frames as rows of the
    decode buffers viewed as one [n_buffers * max_frames, 128, 352, 3] array)."""

    batches: list[tuple[list[tuple[int, tuple[bytes, ...]]], np.ndarray]]
    n_buffers: int
    max_frames: int
    samples: int


def ceiling_shares(stream: ShardStream, workers: int, batch_size: int) -> list[CeilingShare]:
    """The ceiling's share of each of ``max(workers, 1)`` processes: plan slot k's samples."""
    n_slots = max(workers, 1)
    reader = ChunkReader(stream.index)
    shares = []
    try:
        for slot in range(n_slots):
            plan = stream.plan(slot, n_slots)
            chunks = [reader.read(int(c)) for c in plan.visit_chunk]
            max_frames = max((len(c.frames) for c in chunks), default=1)
            last = np.zeros(len(chunks), np.int64)
            last[plan.visit] = np.arange(len(plan))  # fancy assignment: the last write of each visit wins
            buffer_of: dict[int, int] = {}
            free: list[int] = []
            n_buffers, batches = 0, []
            for b0 in range(0, len(plan), batch_size):
                decodes, rows, done = [], [], []
                for pos in range(b0, min(b0 + batch_size, len(plan))):
                    v, chunk = int(plan.visit[pos]), chunks[int(plan.visit[pos])]
                    if v not in buffer_of:
                        if not free:
                            free.append(n_buffers)
                            n_buffers += 1
                        buffer_of[v] = free.pop()
                        decodes.append((buffer_of[v], chunk.frames))
                    window = context_slice(newest_frame(chunk, int(plan.target[pos])), chunk.context_stride)
                    rows.append(buffer_of[v] * max_frames + np.arange(window.start, window.stop, window.step))
                    if last[v] == pos:
                        done.append(v)
                batches.append((decodes, np.concatenate(rows)))
                free += [buffer_of.pop(v) for v in done]  # reusable from the next batch: this one's gather reads it
            shares.append(CeilingShare(batches, max(n_buffers, 1), max_frames, len(plan)))
    finally:
        reader.close()
    return shares


def ceiling_batches(share: CeilingShare, batch_size: int) -> Iterator[np.ndarray]:
    """The share's batches of ``obs`` uint8 [n, 11, 128, 352, 3], each a view of one reused batch
    buffer (valid until the next): its chunks decoded into their buffers, then one gather."""
    frames = np.empty((share.n_buffers * share.max_frames, IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8)
    batch = np.empty((batch_size * CONTEXT_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8)
    for decodes, gather in share.batches:
        for b, jpegs in decodes:
            for i, jpeg in enumerate(jpegs):
                simplejpeg.decode_jpeg(jpeg, "RGB", buffer=frames[b * share.max_frames + i])
        out = batch[: len(gather)]
        np.take(frames, gather, axis=0, out=out, mode="clip")  # mode="raise" would copy via a temporary
        yield out.reshape(-1, CONTEXT_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH, 3)


def run_ceiling_share(share: CeilingShare, batch_size: int) -> None:
    """The timed work of one ceiling process (module docstring)."""
    torch.set_num_threads(1)  # as in a DataLoader worker
    for obs in ceiling_batches(share, batch_size):
        read_every_byte(torch.from_numpy(obs))  # the training process's read, done here: nothing is sent


def _ceiling(shares: list[CeilingShare], batch_size: int, in_process: bool) -> tuple[float, float | None]:
    """(samples/s, samples per CPU second) of the ceiling: ``shares`` run in the calling process
    (``in_process``, as ours with no workers) or one process each, timed from their start."""
    gc.collect()
    start, cpu = time.perf_counter(), _cpu_seconds()
    if in_process:
        for share in shares:
            run_ceiling_share(share, batch_size)
    else:
        procs = [multiprocessing.Process(target=run_ceiling_share, args=(s, batch_size)) for s in shares]
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        failed = [p.exitcode for p in procs if p.exitcode]
        if failed:
            raise RuntimeError(f"ceiling process(es) failed with exit code(s) {failed}")
    wall, cpu_end = time.perf_counter() - start, _cpu_seconds()
    n = sum(s.samples for s in shares)
    return n / wall, (n / (cpu_end - cpu) if cpu is not None and cpu_end is not None and cpu_end > cpu else None)


def _map_loader(ds, cfg: BenchConfig) -> Iterable[dict]:
    g = torch.Generator().manual_seed(cfg.seed)
    while True:
        yield from DataLoader(ds, batch_size=cfg.batch_size, shuffle=True, num_workers=cfg.workers, generator=g)


def run_bench(build_dir: str | Path | None = None, quick: bool = False, cfg: BenchConfig | None = None) -> dict:
    """Samples/s of ours (WebDataset and Parquet shards), GNM-style, LeRobot-style and the
    ceiling (module docstring), and ratios."""
    cfg = cfg or (QUICK if quick else BenchConfig())
    with tempfile.TemporaryDirectory(prefix="fleetdata-loader-bench-") as tmp_name:
        tmp = Path(tmp_name)
        if build_dir is None:
            src = write_synthetic(tmp / "src", synthetic_episodes(cfg.episodes, cfg.ticks, cfg.seed), cfg.seed)
        else:
            src = Path(build_dir)
            missing = [d for d in ("frames", "samples") if not (src / d).is_dir()]
            if missing:
                raise FileNotFoundError(f"{src}: no {' or '.join(missing)} folder (run the frames and labels stages)")
        frames = read_tables(src / "frames")
        samples = [t.filter(pc.equal(t.column("split"), "train")) for t in read_tables(src / "samples").values()]
        samples = [t for t in samples if t.num_rows and t.column("episode_id")[0].as_py() in frames]
        report = write_shards(frames, samples, tmp / "shards", "train", chunk_targets=cfg.chunk_targets)
        kept = pa.concat_tables([complete_targets(frames[t.column("episode_id")[0].as_py()], t) for t in samples])
        write_gnm_layout(frames, tmp / "gnm")
        write_lerobot_layout(frames, tmp / "lerobot")

        def ours(fmt: str, transport: str):
            stream = ShardStream(str(tmp / "shards"), "train", fmt=fmt, config=StreamConfig(seed=cfg.seed))
            return ResumableLoader(stream, cfg.batch_size, num_workers=cfg.workers, transport=transport)

        # Ours is timed over a whole epoch, start-up included: its pool decodes chunks ahead of
        # use, so a short window would miss decoding work. The baselines cost the same per sample
        # throughout; they get a steady-state window after 2 batches per worker.
        warmup = 2 * max(cfg.workers, 1)
        # Run order within a round: each headline ratio's two sides run one after the other
        # (ceiling, ours, gnm, lerobot), so a ratio of one round compares like moments.
        loaders = {  # name -> (make batches, timed samples, warm-up batches)
            "ours": (lambda: ours("wds", "auto"), None, 0),
            "gnm": (lambda: _map_loader(GnmStyleDataset(tmp / "gnm", kept), cfg), cfg.baseline_samples, warmup),
            "lerobot": (
                lambda: _map_loader(LeRobotStyleDataset(tmp / "lerobot", kept), cfg),
                cfg.baseline_samples,
                warmup,
            ),
            "ours_parquet": (lambda: ours("parquet", "auto"), None, 0),
            "ours_chunks": (lambda: ours("wds", "chunks"), None, 0),
            "ours_samples": (lambda: ours("wds", "samples"), None, 0),
        }
        stream = ShardStream(str(tmp / "shards"), "train", fmt="wds", config=StreamConfig(seed=cfg.seed))
        shares = ceiling_shares(stream, cfg.workers, cfg.batch_size)
        rounds: dict[str, list[tuple[float, float | None]]] = {name: [] for name in ("ceiling", *loaders)}
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # the workers own the cores; the trainer's copies run on one thread, for every loader
        try:
            for _ in range(cfg.rounds):
                rounds["ceiling"].append(_ceiling(shares, cfg.batch_size, cfg.workers == 0))
                for name, (make, n, warm) in loaders.items():
                    rounds[name].append(_throughput(make(), n, warm))
        finally:
            torch.set_num_threads(threads)
        del shares
        n_frames = sum(t.num_rows for t in frames.values())
        jpeg_bytes = sum(sum(map(len, t.column("jpeg").to_pylist())) for t in frames.values())

    sps = {name: float(np.median([w for w, _ in v])) for name, v in rounds.items()}
    per_cpu = {
        name: (float(np.median([c for _, c in v])) if all(c for _, c in v) else None) for name, v in rounds.items()
    }

    def ratio(a: str, b: str, per_cpu_s: bool = False) -> float | None:
        """Median over rounds of a's rate over b's in the same round (a ratio of medians would pair
        a quiet moment of one with a busy one of the other)."""
        k = 1 if per_cpu_s else 0
        pairs = [(ra[k], rb[k]) for ra, rb in zip(rounds[a], rounds[b])]
        quotients = [x / y for x, y in pairs if x and y]
        return round(float(np.median(quotients)), 2) if len(quotients) == len(pairs) else None

    return {
        "ours_sps": round(sps["ours"], 1),
        "ours_parquet_sps": round(sps["ours_parquet"], 1),
        "ours_chunks_sps": round(sps["ours_chunks"], 1),
        "ours_samples_sps": round(sps["ours_samples"], 1),
        "gnm_sps": round(sps["gnm"], 1),
        "lerobot_sps": round(sps["lerobot"], 1),
        "ceiling_sps": round(sps["ceiling"], 1),
        "ours_vs_ceiling": ratio("ours", "ceiling"),
        "ours_vs_gnm": ratio("ours", "gnm"),
        "ours_vs_lerobot": ratio("ours", "lerobot"),
        "samples_per_cpu_s": {name: (round(v, 1) if v else None) for name, v in per_cpu.items()},
        "ours_vs_ceiling_per_cpu_s": ratio("ours", "ceiling", per_cpu_s=True),
        "ours_vs_gnm_per_cpu_s": ratio("ours", "gnm", per_cpu_s=True),
        "ours_vs_lerobot_per_cpu_s": ratio("ours", "lerobot", per_cpu_s=True),
        "rounds_sps": {name: [round(w, 1) for w, _ in v] for name, v in rounds.items()},
        "data": {
            "source": str(build_dir) if build_dir else "synthetic",
            "episodes": len(frames),
            "frames": n_frames,
            "samples": report.n_samples,
            "chunks": report.n_chunks,
            "jpeg_mean_bytes": round(jpeg_bytes / n_frames),
            "frames_decoded_per_sample": {
                "ours": round((report.n_samples + 10 * report.n_chunks) / max(report.n_samples, 1), 3),
                "gnm": 11,
                "lerobot": "11 + up to 1 before the keyframe (GOP 2)",
            },
        },
        "config": asdict(cfg),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
