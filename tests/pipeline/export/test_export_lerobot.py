"""The LeRobot v3.0 export of a real build (fleet + SCAND Jackal), checked field by field against
LeRobot's documented v3 layout (lerobot.datasets: utils.py, feature_utils.py, io_utils.py,
dataset_metadata.py, dataset_writer.py, compute_stats.py) without lerobot itself, and against an
independent recomputation from the build's tables; the MP4 decodes to the build's frames; the data
loads with Hugging Face ``datasets``; the same build exports to the same bytes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import datasets
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import simplejpeg

from fleetdata.pipeline.export import lerobot_stats, lerobot_video
from fleetdata.pipeline.export.lerobot import export_lerobot

VIDEO_KEY = "observation.images.front"
# LeRobot v3's fixed parts (lerobot/datasets/utils.py, lerobot/utils/constants.py DEFAULT_FEATURES)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
INFO_TYPES = {
    "codebase_version": str,
    "robot_type": str,
    "total_episodes": int,
    "total_frames": int,
    "total_tasks": int,
    "chunks_size": int,
    "data_files_size_in_mb": int,
    "video_files_size_in_mb": int,
    "fps": int,
    "splits": dict,
    "data_path": str,
    "video_path": str,
    "features": dict,
}
STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
EPISODE_COLUMNS = {
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
    *(f"videos/{VIDEO_KEY}/{k}" for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")),
}
LABELS = ("future_trajectory", "goal", "anchor_id")  # meaningful where sample_valid


@pytest.fixture(scope="module")
def build(tiny_build) -> Path:
    # threads, not processes: a small build does not pay for starting worker processes
    until = "anchors"  # frames, samples and anchors are all the export reads
    _, out, report = tiny_build("lerobot-test", only=["fleet", "scand_jackal"], processes=False, until=until)
    assert not report.failed
    return out


@pytest.fixture(scope="module")
def export(build: Path) -> tuple[Path, dict]:
    out = build.parent / "lerobot"
    return out, export_lerobot(build, out)


@pytest.fixture(scope="module")
def meta(export) -> dict:
    out, _ = export
    episodes = pa.concat_tables(pq.read_table(p) for p in sorted((out / EPISODES_DIR).glob("*/*.parquet")))
    return {
        "info": json.loads((out / "meta/info.json").read_text()),
        "stats": json.loads((out / "meta/stats.json").read_text()),
        "episodes": episodes.to_pylist(),
        "tasks": pd.read_parquet(out / "meta/tasks.parquet"),
    }


@pytest.fixture(scope="module")
def data(export, meta) -> dict[str, np.ndarray]:
    out, _ = export
    files = sorted({(e["data/chunk_index"], e["data/file_index"]) for e in meta["episodes"]})
    table = pa.concat_tables(pq.read_table(out / DATA_PATH.format(chunk_index=c, file_index=f)) for c, f in files)
    return {name: np.array(table.column(name).to_pylist()) for name in table.column_names}


EMBODIMENT = {"fleet": "fleet_delivery", "scand_jackal": "jackal"}


def _train(build: Path) -> list[dict]:
    return [e for e in pq.read_table(build / "episodes.parquet").to_pylist() if e["split"] == "train"]


def _build_table(build: Path, folder: str, episode_id: str) -> pa.Table:
    return pq.read_table(build / folder / f"{episode_id}.parquet")


def test_info_json_has_every_v3_field_with_its_type(build, export, meta):
    info, train = meta["info"], _train(build)
    assert set(info) == set(INFO_TYPES)
    for key, type_ in INFO_TYPES.items():
        assert isinstance(info[key], type_), key
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert (info["data_path"], info["video_path"]) == (DATA_PATH, VIDEO_PATH)
    assert info["total_episodes"] == len(meta["episodes"]) == export[1]["episodes"] == len(train) > 0
    assert info["total_tasks"] == len(meta["tasks"]) == len({e["dataset"] for e in train})
    assert info["splits"] == {"train": f"0:{info['total_episodes']}"}
    assert info["robot_type"] == ",".join(sorted({EMBODIMENT[e["dataset"]] for e in train}))
    for key, ft in info["features"].items():
        assert set(ft) <= {"dtype", "shape", "names", "info"}, key
        assert isinstance(ft["dtype"], str) and all(isinstance(d, int) and d > 0 for d in ft["shape"]), key
        if ft["dtype"] != "video":
            np.dtype(ft["dtype"])  # a numpy dtype name
        if isinstance(ft["names"], list):
            assert len(ft["names"]) == len(ft["shape"]) if ft["dtype"] == "video" else ft["shape"] == [len(ft["names"])]
    for key, dtype in DEFAULT_FEATURES.items():
        assert info["features"][key] == {"dtype": dtype, "shape": [1], "names": None}
    video = info["features"][VIDEO_KEY]
    assert video["shape"] == [128, 352, 3] and video["names"] == ["height", "width", "channels"]
    # LeRobot's get_video_info (datasets/video_utils.py) with its encoder config (configs/video.py):
    # the stream's keys, has_audio, the encoder fields but vcodec as video.<field>, is_depth_map
    assert video["info"] == {
        "video.height": 128,
        "video.width": 352,
        "video.codec": "h264",
        "video.pix_fmt": "yuv420p",
        "video.fps": 20,
        "video.channels": 3,
        "has_audio": False,
        "video.g": 20,
        "video.crf": 20,
        "video.preset": "veryfast",
        "video.fast_decode": 0,
        "video.video_backend": "pyav",
        "video.extra_options": {"bf": 0},
        "is_depth_map": False,
    }
    stream = ["video.height", "video.width", "video.codec", "video.pix_fmt", "video.fps", "video.channels"]
    assert list(video["info"])[:7] == [*stream, "has_audio"] and list(video["info"])[-1] == "is_depth_map"
    # labels are no policy input: LeRobot feeds every observation.* feature to the policy
    assert [k for k in info["features"] if k.startswith("observation.")] == [VIDEO_KEY, "observation.state"]


def test_every_path_resolves_through_the_templates_and_no_file_is_unreferenced(export, meta):
    out, summary = export
    info = meta["info"]
    referenced = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"}
    for e in meta["episodes"]:
        data = info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
        video = info["video_path"].format(
            video_key=VIDEO_KEY,
            chunk_index=e[f"videos/{VIDEO_KEY}/chunk_index"],
            file_index=e[f"videos/{VIDEO_KEY}/file_index"],
        )
        episodes = EPISODES_PATH.format(
            chunk_index=e["meta/episodes/chunk_index"], file_index=e["meta/episodes/file_index"]
        )
        assert (out / data).is_file() and (out / video).is_file() and (out / episodes).is_file()
        referenced |= {data, video, episodes}
    files = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert files == referenced
    assert summary["files"] == len(files) and summary["bytes"] == sum((out / f).stat().st_size for f in files)


def test_data_files_hold_every_declared_feature_with_its_dtype_and_shape(export, meta, data):
    features = {k: ft for k, ft in meta["info"]["features"].items() if ft["dtype"] != "video"}
    out, _ = export
    for path in sorted((out / "data").glob("*/*.parquet")):
        schema = pq.read_schema(path)
        assert set(schema.names) == set(features)
        for key, ft in features.items():
            type_ = schema.field(key).type
            for length in ft["shape"] if ft["shape"] != [1] else []:
                assert pa.types.is_fixed_size_list(type_) and type_.list_size == length, key
                type_ = type_.value_type
            assert type_ == pa.from_numpy_dtype(np.dtype(ft["dtype"])), key
    for key, ft in features.items():
        shape = [] if ft["shape"] == [1] else ft["shape"]
        assert data[key].shape == (meta["info"]["total_frames"], *shape), key


def test_episode_rows_and_indices_are_consistent(build, export, meta, data):
    info, episodes, tasks = meta["info"], meta["episodes"], meta["tasks"]
    assert EPISODE_COLUMNS <= set(episodes[0])
    assert [e["episode_index"] for e in episodes] == list(range(len(episodes)))
    assert episodes[0]["dataset_from_index"] == 0 and episodes[-1]["dataset_to_index"] == info["total_frames"]
    assert len(data["index"]) == info["total_frames"] == export[1]["frames"]
    np.testing.assert_array_equal(data["index"], np.arange(info["total_frames"]))
    video_end_s: dict[tuple, float] = {}
    for prev, e in zip([None, *episodes], episodes, strict=False):
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        assert hi - lo == e["length"] > 0 and (prev is None or lo == prev["dataset_to_index"])
        rows = slice(lo, hi)
        assert (data["episode_index"][rows] == e["episode_index"]).all()
        np.testing.assert_array_equal(data["frame_index"][rows], np.arange(e["length"]))
        np.testing.assert_allclose(data["timestamp"][rows], np.arange(e["length"]) / info["fps"], atol=1e-6)
        (task,) = e["tasks"]
        assert (data["task_index"][rows] == tasks.loc[task, "task_index"]).all()
        assert tasks.iloc[data["task_index"][lo]].name == task  # how LeRobot maps task_index to its string
        file = (e[f"videos/{VIDEO_KEY}/chunk_index"], e[f"videos/{VIDEO_KEY}/file_index"])
        start, end = e[f"videos/{VIDEO_KEY}/from_timestamp"], e[f"videos/{VIDEO_KEY}/to_timestamp"]
        assert start == video_end_s.get(file, 0.0) and end - start == pytest.approx(e["length"] / info["fps"])
        video_end_s[file] = end
    assert tasks.index.name == "task" and list(tasks["task_index"]) == list(range(len(tasks)))
    assert set(tasks.index) == {
        f"navigate sidewalk ({e['dataset']}, {EMBODIMENT[e['dataset']]})" for e in _train(build)
    }


def _relative_pose(x, y, yaw):
    """Poses in the robot frame of the first, by complex numbers (independent of the exporter's maths)."""
    z = (x - x[0] + 1j * (y - y[0])) * np.exp(-1j * yaw[0])
    return np.stack([z.real, z.imag, yaw - yaw[0]], axis=1)


def test_content_equals_the_build(build, meta, data):
    train = _train(build)
    assert {e["fleetdata/episode_id"] for e in meta["episodes"]} == {e["episode_id"] for e in train}
    by_id = {e["episode_id"]: e for e in train}
    for e in meta["episodes"]:
        eid, rows = e["fleetdata/episode_id"], slice(e["dataset_from_index"], e["dataset_to_index"])
        ticks = e["fleetdata/first_tick"] + np.arange(e["length"])
        frames = _build_table(build, "frames", eid)
        assert frames.num_rows == e["length"]  # no frame is missing in the sample data: one run per episode
        tl = _build_table(build, "timeline", eid).to_pydict()
        at = np.searchsorted(tl["tick"], ticks)
        pose = _relative_pose(*(np.array(tl[c])[at] for c in ("x_m", "y_m", "yaw_rad")))
        np.testing.assert_allclose(data["observation.state"][rows], pose, atol=1e-4)
        np.testing.assert_array_equal(
            data["action"][rows], np.stack([np.array(tl["v_mps"])[at], np.array(tl["w_radps"])[at]], 1)
        )
        samples = _build_table(build, "samples", eid).to_pydict()
        valid = np.isin(ticks, samples["tick"])
        assert valid.sum() == len(samples["tick"]) > 0
        np.testing.assert_array_equal(data["sample_valid"][rows], valid)
        srow = np.searchsorted(samples["tick"], ticks[valid])
        np.testing.assert_array_equal(
            data["future_trajectory"][rows][valid],
            np.array(samples["traj_m"], dtype=np.float32)[srow].reshape(-1, 20, 3),
        )
        np.testing.assert_array_equal(data["goal"][rows][valid], np.array(samples["goal_xy_m"], dtype=np.float32)[srow])
        assert (data["future_trajectory"][rows][~valid] == 0).all() and (data["anchor_id"][rows][~valid] == -1).all()
        assignment = pq.read_table(build / "anchors/assignment.parquet", filters=[("episode_id", "=", eid)]).to_pydict()
        anchors = dict(zip(assignment["tick"], assignment["anchor_id"], strict=True))
        assert data["anchor_id"][rows][valid].tolist() == [anchors[t] for t in ticks[valid].tolist()]
        assert (data["dataset_id"][rows] == by_id[eid]["dataset_id"]).all()
        assert (data["embodiment_id"][rows] == by_id[eid]["embodiment_id"]).all()
        assert e["fleetdata/dataset"] == by_id[eid]["dataset"] and e["fleetdata/split"] == "train"


def _expected_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    values = values.astype(np.float64)
    return {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0)}


def test_stats_cover_every_feature_and_equal_numpy(export, build, meta, data):
    info, stats = meta["info"], meta["stats"]
    assert set(stats) == set(info["features"])
    valid = data["sample_valid"]
    for key, ft in info["features"].items():
        assert set(stats[key]) == STAT_KEYS, key
        shape = [3, 1, 1] if ft["dtype"] == "video" else ft["shape"]
        for name in STAT_KEYS - {"count"}:
            assert list(np.shape(stats[key][name])) == shape, (key, name)
            assert all(f"stats/{key}/{name}" in e for e in meta["episodes"])
        if ft["dtype"] == "video":
            continue
        values = data[key][valid] if key in LABELS else data[key]
        assert stats[key]["count"] == [len(values)], key
        for name, expected in _expected_stats(values).items():
            np.testing.assert_allclose(
                np.reshape(stats[key][name], shape), np.reshape(expected, shape), rtol=1e-6, atol=1e-6
            )
        q = {n: np.reshape(stats[key][n], shape) for n in ("min", "q01", "q10", "q50", "q90", "q99", "max")}
        ordered = list(q.values())
        assert all((a <= b + 1e-9).all() for a, b in zip(ordered, ordered[1:], strict=False)), key
    # images: per channel over every frame's pixels, scaled to [0, 1] (integer sums: exact)
    n, total, squares, low, high = 0, np.zeros(3, np.int64), np.zeros(3, np.int64), 255, 0
    for e in meta["episodes"]:
        for jpeg in _build_table(build, "frames", e["fleetdata/episode_id"]).column("jpeg").to_pylist():
            rgb = simplejpeg.decode_jpeg(jpeg, colorspace="RGB")
            px = np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.int64).reshape(3, -1)  # fast reductions
            n, total, squares = n + px.shape[1], total + px.sum(1), squares + (px * px).sum(1)
            low, high = np.minimum(low, px.min(1)), np.maximum(high, px.max(1))
    mean = total / n
    image = {"min": low / 255, "max": high / 255, "mean": mean / 255, "std": np.sqrt(squares / n - mean**2) / 255}
    for name, expected in image.items():
        np.testing.assert_allclose(np.array(stats[VIDEO_KEY][name]).ravel(), expected, rtol=1e-9, atol=1e-9)
    assert stats[VIDEO_KEY]["count"] == [info["total_frames"]]


def _psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(np.float64) - b) ** 2)))


def test_mp4_decodes_to_each_episodes_frames_at_20_fps(export, build, meta):
    out, _ = export
    info = meta["info"]
    by_file: dict[tuple, list[dict]] = {}
    for e in meta["episodes"]:
        by_file.setdefault((e[f"videos/{VIDEO_KEY}/chunk_index"], e[f"videos/{VIDEO_KEY}/file_index"]), []).append(e)
    for (chunk, file), episodes in by_file.items():
        path = out / info["video_path"].format(video_key=VIDEO_KEY, chunk_index=chunk, file_index=file)
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            # what LeRobot's get_video_info reads from the file
            probed = {
                "video.height": stream.height,
                "video.width": stream.width,
                "video.codec": stream.codec.canonical_name,
                "video.pix_fmt": stream.pix_fmt,
                "video.fps": int(stream.base_rate),
                "has_audio": len(container.streams.audio) > 0,
            }
            assert probed.items() <= info["features"][VIDEO_KEY]["info"].items()
            assert probed["video.codec"] == "h264" and probed["video.fps"] == 20
            decoded = [(f.time, f.key_frame, f.to_ndarray(format="rgb24")) for f in container.decode(stream)]
        assert len(decoded) == sum(e["length"] for e in episodes)
        np.testing.assert_allclose([t for t, _, _ in decoded], np.arange(len(decoded)) / 20, atol=1e-9)
        for e in episodes:
            first = round(e[f"videos/{VIDEO_KEY}/from_timestamp"] * 20)
            assert decoded[first][1]  # each episode starts on a keyframe
            jpegs = _build_table(build, "frames", e["fleetdata/episode_id"]).sort_by("tick").column("jpeg").to_pylist()
            frames = range(first, first + e["length"])
            psnr = [_psnr_db(decoded[i][2], simplejpeg.decode_jpeg(jpegs[i - first], colorspace="RGB")) for i in frames]
            assert psnr[0] > 33.0 and min(psnr) > 30.0, (e["episode_index"], psnr[0], min(psnr))


def test_datasets_loads_the_data_folder_and_lerobots_typed_read_works(export, meta):
    out, _ = export
    total = meta["info"]["total_frames"]
    loaded = datasets.load_dataset("parquet", data_dir=str(out / "data"), split="train")
    assert len(loaded) == total
    assert loaded.features["future_trajectory"] == datasets.List(datasets.List(datasets.Value("float32"), 3), 20)
    # LeRobot reads the data files with the features info.json declares (get_hf_features_from_features)
    features = {}
    for key, ft in meta["info"]["features"].items():
        if ft["dtype"] == "video":
            continue
        if ft["shape"] == [1]:
            features[key] = datasets.Value(ft["dtype"])
        elif len(ft["shape"]) == 1:
            features[key] = datasets.List(datasets.Value(ft["dtype"]), length=ft["shape"][0])
        else:
            features[key] = datasets.Array2D(shape=tuple(ft["shape"]), dtype=ft["dtype"])
    files = sorted(str(p) for p in (out / "data").glob("*/*.parquet"))
    typed = datasets.Dataset.from_parquet(files, features=datasets.Features(features)).with_format("numpy")
    assert len(typed) == total and typed[total - 1]["future_trajectory"].shape == (20, 3)
    assert typed[total - 1]["index"] == total - 1


def test_same_build_same_bytes(export, build, tmp_path: Path):
    out, _ = export
    again = tmp_path / "again"
    export_lerobot(build, again)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (out / f).read_bytes() == (again / f).read_bytes(), f


def test_a_non_empty_output_is_replaced_only_with_overwrite(build, tmp_path: Path):
    small = _sub_build(build, tmp_path / "build", [_train(build)[0]["episode_id"]], slice(0, 20))
    out = tmp_path / "out"
    out.mkdir()  # an empty folder is fine
    first = export_lerobot(small, out)
    with pytest.raises(FileExistsError, match="is not empty: give --overwrite to replace it"):
        export_lerobot(small, out)
    (out / "stale.txt").write_text("not part of the export")
    assert export_lerobot(small, out, overwrite=True) == first
    assert not (out / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["build", "out"]  # no temporary folder left beside it


def test_a_failed_export_leaves_the_old_output_and_no_temporary_folder(build, tmp_path: Path, monkeypatch):
    def broken(self, rgb):
        raise RuntimeError("encoder died")

    monkeypatch.setattr(lerobot_video.Mp4Writer, "add", broken)  # in this process: workers=1
    with pytest.raises(RuntimeError, match="encoder died"):
        export_lerobot(build, tmp_path / "new", workers=1)
    old = tmp_path / "old"
    old.mkdir()
    (old / "keep.txt").write_text("previous export")
    with pytest.raises(RuntimeError, match="encoder died"):
        export_lerobot(build, old, overwrite=True, workers=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"] and (old / "keep.txt").read_text() == "previous export"


def _sub_build(build: Path, out: Path, episode_ids: list[str], frames: slice, drop_tick: int | None = None) -> Path:
    """A build of ``episode_ids`` only, each with the frames of the ticks in ``frames`` (less
    ``drop_tick``); their timelines and samples whole."""
    for folder in ("timeline", "samples", "frames"):
        (out / folder).mkdir(parents=True)
    shutil.copy(build / "manifest.json", out)
    episodes = pq.read_table(build / "episodes.parquet")
    keep = pa.compute.is_in(episodes.column("episode_id"), pa.array(episode_ids))
    pq.write_table(episodes.filter(keep), out / "episodes.parquet")
    for eid in episode_ids:
        for folder in ("timeline", "samples"):
            shutil.copy(build / folder / f"{eid}.parquet", out / folder)
        table = _build_table(build, "frames", eid).sort_by("tick")[frames]
        if drop_tick is not None:
            table = table.filter(pa.compute.not_equal(table.column("tick"), drop_tick))
        pq.write_table(table, out / "frames" / f"{eid}.parquet")
    return out


def test_split_all_exports_every_split_each_as_one_range(build, tmp_path: Path):
    with pytest.raises(ValueError, match="split 'nope' is not in the build"):
        export_lerobot(build, tmp_path / "never", split="nope")
    assert not (tmp_path / "never").exists()
    episodes = pq.read_table(build / "episodes.parquet").to_pylist()
    small = _sub_build(build, tmp_path / "build", [e["episode_id"] for e in episodes], slice(0, 30))
    summary = export_lerobot(small, tmp_path / "out", split="all")
    assert (summary["episodes"], summary["frames"]) == (len(episodes), 30 * len(episodes))
    info = json.loads((tmp_path / "out/meta/info.json").read_text())
    rows = pq.read_table(next((tmp_path / "out" / EPISODES_DIR).glob("*/*.parquet"))).to_pylist()
    ranges = {}
    for r in rows:
        ranges.setdefault(r["fleetdata/split"], []).append(r["episode_index"])
    assert info["splits"] == {s: f"{i[0]}:{i[-1] + 1}" for s, i in ranges.items()}
    assert all(i == list(range(i[0], i[-1] + 1)) for i in ranges.values())
    assert sorted(r["fleetdata/split"] for r in rows) == sorted(e["split"] for e in episodes)
    assert list(ranges)[0] == "train" and set(ranges) <= {"train", "val", "eval", "test"}


def test_a_missing_frame_splits_the_episode_in_two(build, tmp_path: Path):
    """A build episode with one frame dropped becomes two LeRobot episodes, each gapless, each
    with its pose relative to its own first tick; the sample at the dropped tick goes with it."""
    eid, dropped = _train(build)[0]["episode_id"], 50
    small = _sub_build(build, tmp_path / "build", [eid], slice(0, 120), drop_tick=dropped)
    summary = export_lerobot(small, tmp_path / "out")
    assert (summary["episodes"], summary["frames"], summary["source_episodes"]) == (2, 119, 1)
    rows = pq.read_table(next((tmp_path / "out" / EPISODES_DIR).glob("*/*.parquet"))).to_pylist()
    assert [(r["fleetdata/first_tick"], r["length"]) for r in rows] == [(0, dropped), (dropped + 1, 120 - dropped - 1)]
    data = pq.read_table(next((tmp_path / "out" / "data").glob("*/*.parquet")))
    state = np.array(data.column("observation.state").to_pylist())
    assert (state[0] == 0).all() and (state[dropped] == 0).all() and not (state[dropped + 1] == 0).all()
    with av.open(str(next((tmp_path / "out" / "videos").rglob("*.mp4")))) as container:
        keyframes = [i for i, f in enumerate(container.decode(video=0)) if f.key_frame]
    assert dropped in keyframes and dropped % lerobot_video.SETTINGS.gop_frames  # forced, not the GOP's
    samples = set(_build_table(build, "samples", eid).column("tick").to_pylist())
    valid = np.array(data.column("sample_valid").to_pylist())
    ticks = np.r_[0:dropped, dropped + 1 : 120]
    np.testing.assert_array_equal(valid, np.isin(ticks, list(samples)))


def test_merged_statistics_equal_those_of_the_union():
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(n, 20, 3)) * (k + 1) + k for k, n in enumerate((1, 7, 30))]
    union = np.concatenate(parts)
    empty = lerobot_stats.empty_stats((20, 3))
    merged = lerobot_stats.merge_stats([empty, *(lerobot_stats.array_stats(p) for p in parts)])
    for name, expected in _expected_stats(union).items():
        np.testing.assert_allclose(merged[name], expected, rtol=1e-12, atol=1e-12)
    assert merged["count"].tolist() == [len(union)]
    # LeRobot's quantile envelope: the parts' smallest lower and largest upper quantiles
    np.testing.assert_array_equal(merged["q10"], np.min([np.quantile(p, 0.10, axis=0) for p in parts], axis=0))
    np.testing.assert_array_equal(merged["q90"], np.max([np.quantile(p, 0.90, axis=0) for p in parts], axis=0))
    assert lerobot_stats.merge_stats([empty, empty]) is empty


def test_image_statistics_from_histograms_equal_numpy_on_the_pixels():
    rng = np.random.default_rng(1)
    images = [rng.integers(10, 240, size=(16, 24, 3), dtype=np.uint8) for _ in range(3)]
    histogram = sum(lerobot_stats.pixel_histogram(i) for i in images)
    got = lerobot_stats.image_stats(histogram, len(images))
    pixels = np.concatenate([i.reshape(-1, 3) for i in images]) / 255.0
    for name, expected in _expected_stats(pixels).items():
        np.testing.assert_allclose(got[name].ravel(), expected, rtol=1e-12)
    for name, q in zip(lerobot_stats.QUANTILE_KEYS, lerobot_stats.QUANTILES, strict=True):
        np.testing.assert_array_equal(got[name].ravel(), np.quantile(pixels, q, axis=0, method="inverted_cdf"))
    assert got["mean"].shape == (3, 1, 1) and got["count"].tolist() == [3]


def test_the_cli_exports_and_refuses_a_non_empty_output(build, tmp_path: Path, capsys):
    from fleetdata.cli import main

    out = tmp_path / "cli"
    assert main(["export", "lerobot", str(build), str(out), "--quiet", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == json.loads((out / "meta/info.json").read_text())["total_episodes"]
    assert main(["export", "lerobot", str(build), str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "not empty: give --overwrite" in err and "overwrite=True" not in err
