"""A build as a LeRobot v3.0 dataset: ``export_lerobot(BUILD, OUT)`` (``fleetdata export lerobot``).

Input: a build folder (:mod:`fleetdata.schemas.layout`); its episodes of one split (or all) that
have frames. Output: OUT, a LeRobot v3.0 dataset (layout and schema as in LeRobot's
``lerobot.datasets``; no lerobot import)::

    meta/info.json                                         schema, fps, counts, path templates
    meta/stats.json                                        per feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                                     task strings (index "task") -> task_index
    meta/episodes/chunk-CCC/file-FFF.parquet               one row per episode: length, file and
                                                           row/time ranges, per-episode stats
    data/chunk-CCC/file-FFF.parquet                        one row per frame (one row group per episode)
    videos/observation.images.front/chunk-CCC/file-FFF.mp4 H.264 of the frames, episodes back to back

One LeRobot episode per gapless run of framed ticks of a build episode (one per build episode
unless a frame is missing), one frame per 20 Hz tick; the features, their units and frames are
:data:`FEATURES` (docs/export.md has the table). Same build, same bytes, for any worker count. OUT
is written in a temporary folder beside it and renamed into place at the end; a non-empty OUT is
refused unless ``overwrite``.

In parallel: :func:`plan_layout` first assigns every episode its data and video file from the run
lengths alone (pure), then each data file and each video file is one job on a process pool (the
JPEG decoding and H.264 encoding, the per-episode statistics), and the parent writes the small
rest (meta/episodes, stats.json, info.json, tasks.parquet) from the jobs' per-episode results.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import simplejpeg
from tqdm import tqdm

from fleetdata.pipeline.export import lerobot_stats as stats
from fleetdata.pipeline.export.lerobot_source import (
    Run,
    read_assignment,
    read_run_extents,
    read_run_jpegs,
    read_runs,
    select_episodes,
    split_rank,
)
from fleetdata.pipeline.export.lerobot_video import SETTINGS, Mp4Writer
from fleetdata.schemas import layout
from fleetdata.schemas.registry import registry_from_document
from fleetdata.schemas.tables import HORIZON_WAYPOINTS, IMAGE_HEIGHT, IMAGE_WIDTH, TICK_HZ, WAYPOINT_HZ

CODEBASE_VERSION = "v3.0"
FPS = TICK_HZ
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILES_SIZE_IN_MB = 100  # a data or episodes file is closed once it holds this much (LeRobot's defaults)
VIDEO_FILES_SIZE_IN_MB = 200  # recorded in info.json: the cap LeRobot's own writer uses when it appends
# A video file is closed once it holds this many frames (15 min at 20 Hz; 200 MB at 11 KB a frame,
# several times the sample data's rate). Frames, not encoded bytes: a byte limit makes each file's
# first episode depend on encoding the file before it, so the files could only be written in turn.
VIDEO_FILE_FRAMES = 18_000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
VIDEO_KEY = "observation.images.front"
TASK = "navigate sidewalk ({dataset}, {embodiment})"


@dataclass(frozen=True)
class Feature:
    """One column of the data files (or the video), as ``meta/info.json`` declares it.
    ``masked``: holds a sample's label, meaningful where ``sample_valid`` only; its statistics
    cover those rows."""

    key: str
    dtype: str  # a numpy dtype name, or "video"
    shape: tuple[int, ...]
    names: list | dict | None = None
    masked: bool = False


WAYPOINT_NAMES = [f"t+{(k + 1) / WAYPOINT_HZ:.1f}s" for k in range(HORIZON_WAYPOINTS)]
# Labels are not "observation.*": LeRobot feeds every observation.* feature to a policy as input.
FEATURES = (
    Feature(VIDEO_KEY, "video", (IMAGE_HEIGHT, IMAGE_WIDTH, 3), ["height", "width", "channels"]),
    Feature("observation.state", "float32", (3,), ["x_m", "y_m", "yaw_rad"]),
    Feature("action", "float32", (2,), ["v_mps", "w_radps"]),
    Feature(
        "future_trajectory",
        "float32",
        (HORIZON_WAYPOINTS, 3),
        {"waypoint": WAYPOINT_NAMES, "component": ["dx_m", "dy_m", "dyaw_rad"]},
        masked=True,
    ),
    Feature("goal", "float32", (2,), ["x_m", "y_m"], masked=True),
    Feature("anchor_id", "int64", (1,), masked=True),
    Feature("sample_valid", "bool", (1,)),
    Feature("dataset_id", "int64", (1,)),
    Feature("embodiment_id", "int64", (1,)),
    Feature("timestamp", "float32", (1,)),
    Feature("frame_index", "int64", (1,)),
    Feature("episode_index", "int64", (1,)),
    Feature("index", "int64", (1,)),
    Feature("task_index", "int64", (1,)),
)
DATA_FEATURES = tuple(f for f in FEATURES if f.dtype != "video")


@dataclass(frozen=True)
class Limits:
    """When a file is closed (once it holds at least this much; an episode never spans two files)
    and how many files a chunk folder holds. The defaults are the export's; smaller ones are
    for tests and benchmarks that need many files from a small build."""

    data_file_bytes: int = DATA_FILES_SIZE_IN_MB << 20  # Arrow bytes of the rows (a function of their count)
    video_file_frames: int = VIDEO_FILE_FRAMES
    episodes_file_bytes: int = DATA_FILES_SIZE_IN_MB << 20  # Arrow bytes of the meta/episodes rows
    chunk_files: int = CHUNKS_SIZE


LIMITS = Limits()


@dataclass(frozen=True)
class PlannedEpisode:
    """Where one LeRobot episode goes: ``source`` indexes the selected build episodes, ``run`` is
    the run's ordinal in that build episode; ``from_index`` its first frame's dataset index;
    ``data_file`` and ``video_file`` (chunk, file) indices; ``video_from_frame`` its first frame's
    index in the video file."""

    episode_index: int
    source: int
    run: int
    first_tick: int
    length: int
    task_index: int
    from_index: int
    data_file: tuple[int, int]
    video_file: tuple[int, int]
    video_from_frame: int


def export_lerobot(
    build: Path,
    out: Path,
    split: str = "train",
    progress: bool = False,
    overwrite: bool = False,
    workers: int | None = None,
    limits: Limits = LIMITS,
) -> dict:
    """Write ``build``'s episodes of ``split`` ("all": every split) as a LeRobot v3.0 dataset in
    ``out``, with ``workers`` processes (None: one per CPU; 1: all in this process; the bytes do
    not depend on it). Returns a summary: ``episodes`` and ``frames`` exported,
    ``source_episodes`` (build episodes used), ``files`` and ``bytes`` written. Raises
    FileExistsError for a non-empty ``out`` without ``overwrite``, ValueError for a split the
    build lacks or one without frames; a job's error is raised here, with ``out`` untouched."""
    build, out = Path(build), Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} is not empty: give --overwrite to replace it")
    episodes = select_episodes(build, split)
    if not episodes:
        raise ValueError(f"the build has no episodes with frames in split {split!r}")
    registry = registry_from_document(json.loads((build / layout.MANIFEST).read_text())["registry"], "manifest")
    embodiments = {e.id: e.name for e in registry.embodiments.values()}
    tasks = [TASK.format(dataset=e["dataset"], embodiment=embodiments[e["embodiment_id"]]) for e in episodes]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        with _Pool(workers or os.cpu_count() or 1) as pool:
            batches = [episodes[i : i + _PLAN_BATCH] for i in range(0, len(episodes), _PLAN_BATCH)]
            extents = [e for part in pool.map(_run_extents, [(build, b) for b in batches]) for e in part]
            planned, task_index = plan_layout(extents, tasks, limits)
            video_jobs, data_jobs = _jobs(build, tmp, episodes, planned)
            n_jobs = len(video_jobs) + len(data_jobs)
            with tqdm(total=n_jobs, unit="file", disable=not progress, desc="export lerobot") as bar:
                # video files first: they are the long jobs; with one, starting processes gains little
                jobs = [*video_jobs, *data_jobs]
                results = pool.map(_job, jobs, done=lambda: bar.update(1), inline=len(video_jobs) <= 1)
        image_stats = [s for part in results[: len(video_jobs)] for s in part]
        data_stats = [s for part in results[len(video_jobs) :] for s in part]
        robot_type = ",".join(sorted({embodiments[e["embodiment_id"]] for e in episodes}))
        _write_meta(tmp, episodes, planned, task_index, image_stats, data_stats, robot_type, limits)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    files = sorted(p for p in out.rglob("*") if p.is_file())
    return {
        "episodes": len(planned),
        "frames": sum(p.length for p in planned),
        "source_episodes": len(episodes),
        "files": len(files),
        "bytes": sum(p.stat().st_size for p in files),
    }


@dataclass
class _Rolling:
    """The chunk and file index of the file being filled, and how much it holds: a file is closed
    once it holds ``limit`` (an episode never spans two files)."""

    limit: int
    chunk_files: int
    chunk_index: int = 0
    file_index: int = 0
    filled: int = 0
    open: bool = False

    def add(self, amount: int) -> tuple[int, int, int, bool]:
        """Put an episode of ``amount`` in the open file (opening one if none is): (chunk, file,
        what the file held before it, whether that closed the file: it is full)."""
        where = (self.chunk_index, self.file_index, self.filled)
        self.filled += amount
        self.open = True
        closed = self.filled >= self.limit
        if closed:
            self.advance()
        return (*where, closed)

    def advance(self) -> None:
        self.file_index += 1
        if self.file_index == self.chunk_files:
            self.chunk_index, self.file_index = self.chunk_index + 1, 0
        self.filled, self.open = 0, False


def plan_layout(
    run_extents: Sequence[Sequence[tuple[int, int]]], tasks: Sequence[str], limits: Limits = LIMITS
) -> tuple[list[PlannedEpisode], dict[str, int]]:
    """Every LeRobot episode's place in the dataset, from the selected build episodes' runs
    ((first tick, length) each: :func:`read_run_extents`) and task strings alone: episodes in order, a task index
    per new task string, data files closed by their rows' Arrow bytes and video files by frames
    (:class:`Limits`). Pure: the same lengths give the same plan. Returns (episodes, task index)."""
    data = _Rolling(limits.data_file_bytes, limits.chunk_files)
    video = _Rolling(limits.video_file_frames, limits.chunk_files)
    task_index: dict[str, int] = {}
    planned: list[PlannedEpisode] = []
    n_frames = 0
    for source, (runs, task) in enumerate(zip(run_extents, tasks, strict=True)):
        for run, (first_tick, n) in enumerate(runs):
            d_chunk, d_file, _, _ = data.add(_data_nbytes(n))
            v_chunk, v_file, v_from, _ = video.add(n)
            planned.append(
                PlannedEpisode(
                    episode_index=len(planned),
                    source=source,
                    run=run,
                    first_tick=first_tick,
                    length=n,
                    task_index=task_index.setdefault(task, len(task_index)),
                    from_index=n_frames,
                    data_file=(d_chunk, d_file),
                    video_file=(v_chunk, v_file),
                    video_from_frame=v_from,
                )
            )
            n_frames += n
    return planned, task_index


@dataclass(frozen=True)
class _FileJob:
    """One data or video file to write: ``path`` under ``root``, its episodes in order, each with
    its build episode row."""

    kind: str  # "data" or "video"
    build: Path
    root: Path
    path: str
    episodes: tuple[tuple[dict, PlannedEpisode], ...]


def _jobs(build: Path, root: Path, episodes: list[dict], planned: list[PlannedEpisode]) -> tuple[list, list]:
    """(video jobs, data jobs) in file order, one per file of the plan."""
    by_file: dict[tuple[str, tuple[int, int]], list] = {}
    for p in planned:
        for kind, where in (("video", p.video_file), ("data", p.data_file)):
            by_file.setdefault((kind, where), []).append((episodes[p.source], p))
    jobs: dict[str, list[_FileJob]] = {"video": [], "data": []}
    for (kind, (chunk, file)), members in by_file.items():
        template = DATA_PATH if kind == "data" else VIDEO_PATH
        path = template.format(video_key=VIDEO_KEY, chunk_index=chunk, file_index=file)
        jobs[kind].append(_FileJob(kind, build, root, path, tuple(members)))
    return jobs["video"], jobs["data"]


_PLAN_BATCH = 256  # build episodes per planning call: one pool round trip reads many tick columns


def _run_extents(item: tuple[Path, list[dict]]) -> list[list[tuple[int, int]]]:
    build, episodes = item
    return [read_run_extents(build, e) for e in episodes]


def _job(job: _FileJob) -> list:
    return _write_video_file(job) if job.kind == "video" else _write_data_file(job)


def _write_video_file(job: _FileJob) -> list[stats.Stats]:
    """Encode the job's episodes' frames back to back into its MP4; each episode's image stats."""
    path = job.root / job.path
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = Mp4Writer(path, FPS, IMAGE_WIDTH, IMAGE_HEIGHT)
    out, runs, runs_of = [], [], None
    for episode, p in job.episodes:
        if runs_of != episode["episode_id"]:  # an episode's runs are consecutive: read it once
            runs, runs_of = read_run_jpegs(job.build, episode), episode["episode_id"]
        jpegs = runs[p.run]
        if writer.frames != p.video_from_frame or len(jpegs) != p.length:
            raise RuntimeError(f"{job.path}: episode {p.episode_index} is not where the plan put it")
        histogram = np.zeros((3, 256), dtype=np.int64)
        writer.start_episode()
        for jpeg in jpegs:
            rgb = simplejpeg.decode_jpeg(jpeg, colorspace="RGB")
            histogram += stats.pixel_histogram(rgb)
            writer.add(rgb)
        out.append(stats.image_stats(histogram, p.length))
    writer.close()
    return out


def _write_data_file(job: _FileJob) -> list[dict[str, stats.Stats]]:
    """Write the job's episodes' rows (one row group each) into its Parquet file; each
    episode's data feature stats."""
    path = job.root / job.path
    path.parent.mkdir(parents=True, exist_ok=True)
    assignment = read_assignment(job.build, [e["episode_id"] for e, _ in job.episodes])
    out, runs, runs_of = [], [], None
    writer: pq.ParquetWriter | None = None
    try:
        for episode, p in job.episodes:
            if runs_of != episode["episode_id"]:
                runs, runs_of = (
                    list(read_runs(job.build, episode, jpegs=False, assignment=assignment)),
                    episode["episode_id"],
                )
            columns = _data_columns(runs[p.run], p.episode_index, p.from_index, p.task_index)
            table = _data_table(columns)
            if table.nbytes != _data_nbytes(p.length):
                raise RuntimeError(f"{job.path}: episode {p.episode_index}'s rows are not the size the plan assumed")
            if writer is None:
                writer = pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True)
            writer.write_table(table)
            out.append(_data_stats(columns))
    finally:
        if writer is not None:
            writer.close()
    return out


@lru_cache(maxsize=4096)
def _data_nbytes(n: int) -> int:
    """Arrow bytes of ``n`` data rows (fixed-width columns: a function of ``n`` only)."""
    zeros = {f.key: np.zeros((n, *f.shape) if f.shape != (1,) else n, dtype=f.dtype) for f in DATA_FEATURES}
    return _data_table(zeros).nbytes


def _write_meta(
    root: Path,
    episodes: list[dict],
    planned: list[PlannedEpisode],
    task_index: dict[str, int],
    image_stats: list[stats.Stats],
    data_stats: list[dict[str, stats.Stats]],
    robot_type: str,
    limits: Limits,
) -> None:
    """The episodes files, tasks, stats.json and info.json from the plan and the jobs' per-episode
    statistics (merged in episode order, so the sums are those of one pass)."""
    tasks = list(task_index)
    meta = _Rolling(limits.episodes_file_bytes, limits.chunk_files)
    rows: list[pa.Table] = []
    dataset_stats: dict[str, stats.Stats] = {}
    splits: dict[str, list[int]] = {}
    for p, image, data in zip(planned, image_stats, data_stats, strict=True):
        source = episodes[p.source]
        ep_stats = {VIDEO_KEY: image, **data}
        video_from_s = p.video_from_frame / FPS
        row = {
            "episode_index": p.episode_index,
            "tasks": [tasks[p.task_index]],
            "length": p.length,
            "data/chunk_index": p.data_file[0],
            "data/file_index": p.data_file[1],
            "dataset_from_index": p.from_index,
            "dataset_to_index": p.from_index + p.length,
            f"videos/{VIDEO_KEY}/chunk_index": p.video_file[0],
            f"videos/{VIDEO_KEY}/file_index": p.video_file[1],
            f"videos/{VIDEO_KEY}/from_timestamp": video_from_s,
            f"videos/{VIDEO_KEY}/to_timestamp": video_from_s + p.length / FPS,
            **{f"stats/{key}/{name}": value for key, s in ep_stats.items() for name, value in stats.to_json(s).items()},
            # where the episode comes from in the build
            "fleetdata/episode_id": source["episode_id"],
            "fleetdata/first_tick": p.first_tick,
            "fleetdata/dataset": source["dataset"],
            "fleetdata/robot_instance": source["robot_instance"],
            "fleetdata/split": source["split"],
        }
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = meta.chunk_index, meta.file_index
        table = pa.Table.from_pylist([row])
        rows.append(table)
        chunk, file, _, closed = meta.add(table.nbytes)
        if closed:
            _write_episodes(root, rows, (chunk, file))
            rows = []
        for key, s in ep_stats.items():
            dataset_stats[key] = stats.merge_stats([dataset_stats[key], s]) if key in dataset_stats else s
        splits.setdefault(source["split"], []).append(p.episode_index)
    if rows:
        _write_episodes(root, rows, (meta.chunk_index, meta.file_index))
    _write_tasks(root / TASKS_PATH, task_index)
    # a label no row has (no samples at all) has no statistics
    _write_json(root / STATS_PATH, {key: stats.to_json(s) for key, s in dataset_stats.items() if s["count"][0] > 0})
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(planned),
        "total_frames": sum(p.length for p in planned),
        "total_tasks": len(task_index),
        "chunks_size": limits.chunk_files,
        "data_files_size_in_mb": limits.data_file_bytes >> 20,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": FPS,
        # episodes are ordered by split, so each split is one range
        "splits": {s: f"{idx[0]}:{idx[-1] + 1}" for s, idx in sorted(splits.items(), key=lambda kv: split_rank(kv[0]))},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": {f.key: _feature_info(f) for f in FEATURES},
    }
    _write_json(root / INFO_PATH, info)


def _write_episodes(root: Path, rows: list[pa.Table], where: tuple[int, int]) -> None:
    """One meta/episodes file of ``rows`` at (chunk, file) ``where``."""
    path = root / EPISODES_PATH.format(chunk_index=where[0], file_index=where[1])
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.concat_tables(rows).combine_chunks(), path, compression="snappy")


class _Pool:
    """``workers`` processes (spawned: safe beside threads), or this process for 1."""

    def __init__(self, workers: int):
        self.workers = workers
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> _Pool:
        return self

    def __exit__(self, *exc) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    def map(self, fn: Callable, items: list, done: Callable[[], object] = lambda: None, inline: bool = False) -> list:
        """``fn(item)`` of each item, in item order (``inline``: in this process); ``done()``
        after each. The first error is raised; the calls not yet started are cancelled, the
        running ones end first."""
        if self.workers <= 1 or len(items) <= 1 or inline:
            results = []
            for item in items:
                results.append(fn(item))
                done()
            return results
        if self._executor is None:
            context = multiprocessing.get_context("spawn")
            self._executor = ProcessPoolExecutor(max_workers=self.workers, mp_context=context)
        futures = [self._executor.submit(fn, item) for item in items]
        for future in as_completed(futures):
            future.result()  # raises the call's error
            done()
        return [f.result() for f in futures]


def _data_columns(run: Run, episode_index: int, first_index: int, task_index: int) -> dict[str, np.ndarray]:
    """Every data feature's values for one run, (n, *shape) arrays ((n,) for shape (1,))."""
    n = len(run.ticks)
    frame_index = np.arange(n, dtype=np.int64)
    return {
        "observation.state": run.pose,
        "action": run.velocity,
        "future_trajectory": run.future_trajectory_m,
        "goal": run.goal_xy_m,
        "anchor_id": run.anchor_id,
        "sample_valid": run.sample_valid,
        "dataset_id": np.full(n, run.episode["dataset_id"], dtype=np.int64),
        "embodiment_id": np.full(n, run.episode["embodiment_id"], dtype=np.int64),
        "timestamp": (frame_index / FPS).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": np.full(n, episode_index, dtype=np.int64),
        "index": first_index + frame_index,
        "task_index": np.full(n, task_index, dtype=np.int64),
    }


def _data_stats(columns: dict[str, np.ndarray]) -> dict[str, stats.Stats]:
    """One episode's statistics of each data feature (a masked one over its valid rows)."""
    out = {}
    valid = columns["sample_valid"]
    for f in DATA_FEATURES:
        values = columns[f.key][valid] if f.masked else columns[f.key]
        out[f.key] = stats.array_stats(values) if len(values) else stats.empty_stats(f.shape)
    return out


def _data_table(columns: dict[str, np.ndarray]) -> pa.Table:
    """The data rows as the ``datasets`` library types them: shape (1,) a plain column, (k,) and
    (r, c) fixed-size lists (nested for (r, c)), with the ``huggingface`` schema metadata that
    names those features. (LeRobot reads (r, c) as an ``Array2D``, which these lists cast to.)"""
    arrays, hf = {}, {}
    for f in DATA_FEATURES:
        values = columns[f.key]
        array = pa.array(values.ravel(), type=pa.from_numpy_dtype(np.dtype(f.dtype)))
        feature: dict[str, object] = {"dtype": f.dtype, "_type": "Value"}
        if f.shape != (1,):
            for length in reversed(f.shape):
                array = pa.FixedSizeListArray.from_arrays(array, length)
                feature = {"feature": feature, "length": length, "_type": "List"}
        arrays[f.key] = array
        hf[f.key] = feature
    table = pa.table(arrays)
    return table.replace_schema_metadata({"huggingface": json.dumps({"info": {"features": hf}})})


def _feature_info(f: Feature) -> dict:
    info = {"dtype": f.dtype, "shape": list(f.shape), "names": f.names}
    if f.dtype == "video":
        # The keys and order of LeRobot's get_video_info (datasets/video_utils.py) given the encoder
        # config: what the stream says, has_audio, every VideoEncoderConfig field but vcodec as
        # video.<field> (configs/video.py VIDEO_ENCODER_INFO_FIELD_NAMES), then is_depth_map, which
        # LeRobot now writes unprefixed (it migrates a legacy video.is_depth_map to it).
        info["info"] = {
            "video.height": f.shape[0],
            "video.width": f.shape[1],
            "video.codec": "h264",
            "video.pix_fmt": SETTINGS.pix_fmt,
            "video.fps": FPS,
            "video.channels": f.shape[2],
            "has_audio": False,
            "video.g": SETTINGS.gop_frames,
            "video.crf": SETTINGS.crf,
            "video.preset": SETTINGS.preset,
            "video.fast_decode": 0,
            "video.video_backend": "pyav",
            "video.extra_options": dict(SETTINGS.extra_options),
            "is_depth_map": False,
        }
    return info


def _write_tasks(path: Path, tasks: dict[str, int]) -> None:
    """``meta/tasks.parquet`` as pandas writes LeRobot's: a ``task_index`` column indexed by the
    task strings (pandas metadata, so ``pd.read_parquet`` restores the "task" index)."""
    names = list(tasks)
    table = pa.table({"task_index": pa.array([tasks[t] for t in names], pa.int64()), "task": pa.array(names)})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": None}
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path, compression="snappy")


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4) + "\n")


def _replace_dir(tmp: Path, out: Path) -> None:
    """Put the finished ``tmp`` at ``out``: an old ``out`` is moved aside first and removed after,
    so ``out`` is always either the old dataset or the whole new one."""
    old = out.with_name(f".{out.name}.{os.getpid()}.old")
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)
