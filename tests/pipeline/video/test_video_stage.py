"""The video stage on real sample logs (H.264 MCAP, JPEG and raw ROS1 bags), clean and broken.

Logs come from the sample generator (short, small), timelines from the ingest stage; broken copies
are made the way logs break: a truncated or garbled H.264 packet, a recording that starts mid-GOP,
truncated / non-image JPEG payloads, a truncated bag, a missing calibration.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import Reader as Ros2Reader
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, plan_logs, run_job
from fleetdata.pipeline.sample_data.messages import ros1_typestore, ros2_typestore
from fleetdata.pipeline.video.calibration import load_calibration
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.pipeline.video.undistort import MapCache
from fleetdata.pipeline.video.view import TargetView, default_view
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH
from fleetdata.schemas.validate import validate_parquet
from fleetdata.storage.atomic import write_json_atomic
from tests.faults import keyframe_messages

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
VIDEO = "/camera/front/h264"
JPEG_TOPIC, RAW_TOPIC = "/camera/rgb/image_raw/compressed", "/camera/rgb/image_raw"
LOG_S = 6.0


@dataclasses.dataclass(frozen=True)
class Log:
    path: Path
    dataset: str
    robot: str
    calibration: Path

    def ingest(self, path: Path | None = None) -> list:
        """(episode_id, timeline) pairs from the ingest stage, for this log or a rewritten copy."""
        path = path or self.path
        ref = SourceRef(path, path.name, self.dataset, self.robot, self.calibration)
        return sorted(ingest_log(ref, DATASETS, EMBODIMENTS).timelines.items())

    def video(self, out: Path, episodes=None, path: Path | None = None, **kw):
        path = path or self.path
        episodes = self.ingest(path) if episodes is None else episodes
        kw.setdefault("calibration_path", self.calibration)
        return undistort_log(
            path, DATASETS[self.dataset], episodes, view=kw.pop("view", None), out_dir=out, source=path.name, **kw
        )


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Log]:
    """A 6 s fleet segment (H.264, 320x180, keyframe every 40 frames) and a 6 s SCAND Jackal bag."""
    out = tmp_path_factory.mktemp("video_logs")
    (out / "truth").mkdir()
    (out / "calibration").mkdir()
    jobs = plan_logs(SampleDataConfig(out=out, seed=5, minutes=0.1, width=320, height=180))
    picked = {ds: next(j for j in jobs if j.spec.dataset == ds) for ds in ("fleet", "scand_jackal")}
    result = {}
    threads = cv2.getNumThreads()
    for ds, job in picked.items():
        job = dataclasses.replace(job, spec=dataclasses.replace(job.spec, duration_s=LOG_S))
        cal = out / "calibration" / f"{job.spec.robot_instance}.json"
        write_json_atomic(job.calibration, cal)
        run_job(str(out), job, 90)
        result[ds] = Log(out / job.path, ds, job.spec.robot_instance, cal)
    cv2.setNumThreads(threads)  # rendering sets OpenCV to one thread for the whole process
    return result


@pytest.fixture(scope="module")
def clean(logs, tmp_path_factory) -> dict:
    """The clean fleet run: episodes, result, and JPEG bytes by source frame stamp."""
    out = tmp_path_factory.mktemp("clean")
    episodes = logs["fleet"].ingest()
    result = logs["fleet"].video(out, episodes)
    return {"episodes": episodes, "result": result, "out": out, "by_stamp": _by_stamp(result)}


def _rows(result, ep_id: str) -> list[dict]:
    return pq.read_table(result.paths[ep_id]).to_pylist()


def _by_stamp(result) -> dict[int, bytes]:
    return {r["t_ns"] + r["frame_offset_ns"]: r["jpeg"] for ep in result.paths for r in _rows(result, ep)}


def _ticks_with_frames(timeline, lo: int = 0, hi: int = 1 << 30) -> set[int]:
    fi = timeline.column("frame_index").to_numpy()
    return set(timeline.column("tick").to_numpy()[(fi >= lo) & (fi < hi)].tolist())


def rewrite_video(src: Path, dst: Path, edit) -> None:
    """Copy a rosbag2 MCAP log; each video message (index i on the topic) goes through edit(i, msg),
    which returns the message to write, raw bytes to write instead, or None to drop it."""
    store = ros2_typestore()
    with Ros2Reader(src) as reader, Ros2Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        index = 0
        for c, recv, raw in reader.messages():
            if c.topic == VIDEO:
                msg = edit(index, store.deserialize_cdr(raw, c.msgtype))
                index += 1
                if msg is None:
                    continue
                raw = msg if isinstance(msg, bytes) else store.serialize_cdr(msg, c.msgtype)
            writer.write(conns[c.id], recv, raw)


def test_clean_fleet_log_gives_one_frame_per_tick_with_a_frame(clean, logs):
    ((ep_id, timeline),) = clean["episodes"]
    result = clean["result"]
    assert result.problems == [] and result.quarantine.num_rows == 0
    assert validate_parquet(result.paths[ep_id], "frames") == result.frames[ep_id]
    rows = _rows(result, ep_id)
    assert [r["tick"] for r in rows] == sorted(_ticks_with_frames(timeline))
    by_tick = {t: i for i, t in enumerate(timeline.column("tick").to_pylist())}
    for r in rows:
        i = by_tick[r["tick"]]
        assert (r["t_ns"], r["frame_offset_ns"]) == (
            timeline["t_ns"][i].as_py(),
            timeline["frame_offset_ns"][i].as_py(),
        )
        assert (r["width"], r["height"], r["view_id"]) == (IMAGE_WIDTH, IMAGE_HEIGHT, result.view_id)
    img = cv2.imdecode(np.frombuffer(rows[len(rows) // 2]["jpeg"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (IMAGE_HEIGHT, IMAGE_WIDTH, 3) and 40 < img.mean() < 220


def test_same_inputs_give_byte_identical_frames(clean, logs, tmp_path: Path):
    again = logs["fleet"].video(tmp_path, clean["episodes"])
    for ep, path in again.paths.items():
        assert path.read_bytes() == clean["result"].paths[ep].read_bytes()


@pytest.mark.parametrize("damage", ["truncated", "garbled", "not a message"])
def test_corrupt_h264_packet_quarantines_its_span_and_the_rest_decodes(clean, logs, tmp_path: Path, damage: str):
    bad = 50
    keys = keyframe_messages(logs["fleet"].path, VIDEO)
    next_key = min(k for k in keys if k > bad)

    def edit(i, msg):
        if i == bad:
            data = bytes(msg.data)
            if damage == "not a message":
                return b"\x00\x01\x00\x00 broken CDR"
            if damage == "truncated":
                data = data[: len(data) // 3]
            else:
                data = data[:40] + bytes(b ^ 0x5A for b in data[40:])
            msg = dataclasses.replace(msg, data=np.frombuffer(data, np.uint8))
        return msg

    broken = tmp_path / f"{damage}_seg"
    rewrite_video(logs["fleet"].path, broken, edit)
    ((ep_id, timeline),) = clean["episodes"]
    result = logs["fleet"].video(tmp_path / "out", clean["episodes"], path=broken)
    rows = _rows(result, ep_id)
    lost = _ticks_with_frames(timeline, bad, next_key)
    assert lost and {r["tick"] for r in rows} == _ticks_with_frames(timeline) - lost
    clean_rows = {r["tick"]: r["jpeg"] for r in _rows(clean["result"], ep_id)}
    assert all(r["jpeg"] == clean_rows[r["tick"]] for r in rows), "frames outside the span are untouched"
    (problem,) = result.problems
    t = dict(zip(timeline.column("tick").to_pylist(), timeline.column("t_ns").to_pylist()))
    assert problem.reason == "corrupt_frame"
    assert broken.name in problem.detail and f"source frames {bad}..{next_key - 1}" in problem.detail
    assert (problem.t_start_ns, problem.t_end_ns) == (t[min(lost)], t[max(lost)])
    q = result.quarantine.to_pylist()
    assert [(r["stage"], r["episode_id"], r["reason"]) for r in q] == [("video", ep_id, "corrupt_frame")]


def test_stream_starting_before_a_keyframe_loses_only_the_frames_before_it(clean, logs, tmp_path: Path):
    skip = 15  # the recording starts 15 frames into a GOP
    first_key = min(k for k in keyframe_messages(logs["fleet"].path, VIDEO) if k > skip) - skip
    late = tmp_path / "late_seg"
    rewrite_video(logs["fleet"].path, late, lambda i, msg: None if i < skip else msg)
    episodes = logs["fleet"].ingest(late)
    ((ep_id, timeline),) = episodes
    result = logs["fleet"].video(tmp_path / "out", episodes, path=late)
    rows = _rows(result, ep_id)
    lost = _ticks_with_frames(timeline, 0, first_key)
    assert lost and {r["tick"] for r in rows} == _ticks_with_frames(timeline) - lost
    assert all(r["jpeg"] == clean["by_stamp"][r["t_ns"] + r["frame_offset_ns"]] for r in rows)
    (problem,) = result.problems
    assert problem.reason == "no_keyframe_yet" and "first keyframe" in problem.detail
    assert f"source frames 0..{first_key - 1}" in problem.detail and late.name in problem.detail


def rewrite_images(src: Path, dst: Path, edit, raw_encoding: str | None = None) -> None:
    """Copy a ROS1 bag; image messages (index i) go through edit(i, msg). With raw_encoding, images
    are re-published as sensor_msgs/Image (rows padded by 8 bytes) on RAW_TOPIC; with "png", as PNG
    CompressedImages."""
    store = ros1_typestore()
    image_cls = store.types["sensor_msgs/msg/Image"]
    with Ros1Reader(src) as reader, Ros1Writer(dst) as writer:
        out = {}
        for c in reader.connections:
            if c.topic == JPEG_TOPIC and raw_encoding not in (None, "png"):
                out[c.id] = (
                    writer.add_connection(RAW_TOPIC, "sensor_msgs/msg/Image", typestore=store),
                    "sensor_msgs/msg/Image",
                )
            else:
                out[c.id] = (writer.add_connection(c.topic, c.msgtype, typestore=store), c.msgtype)
        index = 0
        for c, recv, raw in reader.messages():
            conn, msgtype = out[c.id]
            msg = store.deserialize_ros1(raw, c.msgtype)
            if c.topic == JPEG_TOPIC:
                msg = edit(index, msg)
                index += 1
                if raw_encoding == "png":
                    png = cv2.imencode(".png", cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR))[1]
                    msg = dataclasses.replace(msg, format="png", data=png.ravel())
                elif raw_encoding:
                    bgr = cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR)
                    pixels = {"bgr8": bgr, "rgb8": bgr[..., ::-1], "mono8": cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)}[
                        raw_encoding
                    ]
                    pixels = pixels.reshape(pixels.shape[0], -1)
                    step = pixels.shape[1] + 8
                    padded = np.zeros((pixels.shape[0], step), np.uint8)
                    padded[:, : pixels.shape[1]] = pixels
                    msg = image_cls(
                        header=msg.header,
                        height=bgr.shape[0],
                        width=bgr.shape[1],
                        encoding=raw_encoding,
                        is_bigendian=0,
                        step=step,
                        data=padded.ravel(),
                    )
            writer.write(conn, recv, store.serialize_ros1(msg, msgtype))


def test_bad_jpegs_lose_only_their_ticks(logs, tmp_path: Path):
    jackal = logs["scand_jackal"]
    episodes = jackal.ingest()
    ((ep_id, timeline),) = episodes
    clean = jackal.video(tmp_path / "clean", episodes)

    def edit(i, msg):
        if i in (30, 45, 60):
            data = bytes(msg.data)
            if i == 45:  # a stray marker in the entropy data: libjpeg decodes it with a warning (and garbage)
                mid = len(data) // 2
                data = data[:mid] + b"\xff\xd5" + data[mid + 2 :]
            data = data[: len(data) // 2] if i == 30 else b"not an image at all" if i == 60 else data
            msg = dataclasses.replace(msg, data=np.frombuffer(data, np.uint8))
        return msg

    broken = tmp_path / "broken.bag"
    rewrite_images(jackal.path, broken, edit)
    result = jackal.video(tmp_path / "out", episodes, path=broken)
    lost = set().union(*(_ticks_with_frames(timeline, i, i + 1) for i in (30, 45, 60)))
    rows = _rows(result, ep_id)
    assert lost and {r["tick"] for r in rows} == _ticks_with_frames(timeline) - lost
    clean_rows = {r["tick"]: r["jpeg"] for r in _rows(clean, ep_id)}
    assert all(r["jpeg"] == clean_rows[r["tick"]] for r in rows)
    assert [p.reason for p in result.problems] == ["corrupt_frame"] * 3
    assert "truncated JPEG" in result.problems[0].detail and "not decode cleanly" in result.problems[1].detail
    assert "neither JPEG nor PNG" in result.problems[2].detail


def test_a_bag_damaged_part_way_keeps_the_frames_before_the_damage(logs, tmp_path: Path):
    jackal = logs["scand_jackal"]
    episodes = jackal.ingest()
    ((ep_id, _),) = episodes
    clean = _rows(jackal.video(tmp_path / "clean", episodes), ep_id)
    data = bytearray(jackal.path.read_bytes())
    at = len(data) // 3
    data[at : at + 4000] = bytes(4000)  # a zeroed stretch, as a bad disk block leaves it
    broken = tmp_path / "zeroed.bag"
    broken.write_bytes(bytes(data))
    result = jackal.video(tmp_path / "out", episodes, path=broken)
    rows = _rows(result, ep_id)
    assert 0 < len(rows) < len(clean) and rows == clean[: len(rows)]
    (problem,) = result.problems
    assert problem.reason == "unreadable" and "cannot be read after" in problem.detail
    assert (problem.t_start_ns, problem.t_end_ns) == (clean[len(rows)]["t_ns"], clean[-1]["t_ns"])


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "png"])
def test_raw_and_png_images(logs, tmp_path: Path, encoding: str):
    """Raw images (rows padded) and PNGs holding the JPEG's decoded pixels give the same frames."""
    jackal = logs["scand_jackal"]
    episodes = jackal.ingest()
    compressed = jackal.video(tmp_path / "jpeg", episodes)
    raw_bag = tmp_path / f"{encoding}.bag"
    rewrite_images(jackal.path, raw_bag, lambda i, msg: msg, raw_encoding=encoding)
    raw_episodes = jackal.ingest(raw_bag)
    assert [tl.column("frame_index").to_pylist() for _, tl in raw_episodes] == [
        tl.column("frame_index").to_pylist() for _, tl in episodes
    ]
    result = jackal.video(tmp_path / "raw", raw_episodes, path=raw_bag)
    assert result.problems == []
    ((ep_id, _),) = episodes
    ((raw_id, _),) = raw_episodes
    ref, got = _rows(compressed, ep_id), _rows(result, raw_id)
    assert [r["tick"] for r in got] == [r["tick"] for r in ref]
    if encoding != "mono8":  # same pixels as the decoded JPEGs: the same output bytes
        assert all(a["jpeg"] == b["jpeg"] for a, b in zip(ref, got))
    else:
        a = cv2.imdecode(np.frombuffer(got[40]["jpeg"], np.uint8), cv2.IMREAD_COLOR)
        b = cv2.cvtColor(
            cv2.imdecode(np.frombuffer(ref[40]["jpeg"], np.uint8), cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2BGR
        )
        assert np.abs(a.astype(int)[..., 0] - a[..., 2]).max() <= 2 and cv2.PSNR(a, b) > 30


def test_several_episodes_of_one_log(clean, logs, tmp_path: Path):
    ((ep_id, timeline),) = clean["episodes"]
    half = timeline.num_rows // 2
    episodes = [("first_half", timeline.slice(0, half)), ("second_half", timeline.slice(half))]
    result = logs["fleet"].video(tmp_path, episodes)
    assert result.problems == []
    clean_rows = _rows(clean["result"], ep_id)
    got = _rows(result, "first_half") + _rows(result, "second_half")
    assert [(r["tick"], r["jpeg"]) for r in got] == [(r["tick"], r["jpeg"]) for r in clean_rows]


def test_unusable_inputs_give_empty_frames_and_one_problem_per_episode(clean, logs, tmp_path: Path):
    fleet = logs["fleet"]
    ((ep_id, _),) = clean["episodes"]
    garbage = tmp_path / "garbage.json"
    garbage.write_bytes(b'{"camera": {"model": "opencv_fisheye", \xff\xfe')
    cases = {
        "missing_calibration": fleet.video(tmp_path / "a", clean["episodes"], calibration_path=tmp_path / "nope.json"),
        "bad_calibration": fleet.video(tmp_path / "d", clean["episodes"], calibration_path=garbage),
        "missing_topic": undistort_log(
            fleet.path,
            dataclasses.replace(DATASETS["fleet"], topics={"video": ("/nope",)}),
            clean["episodes"],
            fleet.calibration,
            None,
            tmp_path / "b",
        ),
    }
    bag = tmp_path / "truncated.bag"
    bag.write_bytes(logs["scand_jackal"].path.read_bytes()[:4200])  # no readable chunk at all
    cases["unreadable"] = undistort_log(
        bag,
        DATASETS["scand_jackal"],
        [(ep_id, clean["episodes"][0][1])],
        logs["scand_jackal"].calibration,
        None,
        tmp_path / "c",
    )
    for reason, result in cases.items():
        assert [p.reason for p in result.problems] == [reason]
        assert result.frames == {ep_id: 0} and validate_parquet(result.paths[ep_id], "frames") == 0
        assert result.quarantine.to_pylist()[0]["episode_id"] == ep_id


def test_damage_no_tick_uses_is_still_reported(clean, logs, tmp_path: Path):
    ((ep_id, timeline),) = clean["episodes"]
    fi = timeline.column("frame_index").to_numpy()
    episodes = [("early", timeline.filter(fi < 40)), ("late", timeline.filter(fi >= 85))]

    def edit(i, msg):
        return dataclasses.replace(msg, data=msg.data[:200]) if i == 50 else msg

    broken = tmp_path / "seg"
    rewrite_video(logs["fleet"].path, broken, edit)
    result = logs["fleet"].video(tmp_path / "out", episodes, path=broken)
    assert result.frames == {
        "early": len(_ticks_with_frames(timeline, 0, 40)),
        "late": len(_ticks_with_frames(timeline, 85)),
    }
    (row,) = result.quarantine.to_pylist()
    assert row["episode_id"] is None and row["reason"] == "corrupt_frame" and "no tick uses them" in row["detail"]


def test_view_and_cache_are_the_callers(clean, logs, tmp_path: Path):
    cache = MapCache()
    view = TargetView(hfov_deg=100.0, pitch_down_deg=10.0)
    first = logs["fleet"].video(tmp_path / "a", clean["episodes"], view=view, cache=cache)
    second = logs["fleet"].video(tmp_path / "b", clean["episodes"], view=view, cache=cache, jpeg_quality=50)
    assert first.view_id == second.view_id == view.view_id != clean["result"].view_id
    assert (cache.misses, cache.hits) == (1, 1)
    ((ep_id, _),) = clean["episodes"]
    assert second.paths[ep_id].stat().st_size < first.paths[ep_id].stat().st_size


def test_a_datasets_pinned_field_of_view_sets_the_default_view(logs, tmp_path: Path):
    jackal = logs["scand_jackal"]
    assert DATASETS["scand_jackal"].camera.view_hfov_deg == 60
    episodes = jackal.ingest()
    pinned = dataclasses.replace(
        DATASETS["scand_jackal"], camera=dataclasses.replace(DATASETS["scand_jackal"].camera, view_hfov_deg=45.0)
    )
    result = undistort_log(jackal.path, pinned, episodes, jackal.calibration, None, tmp_path, source=jackal.path.name)
    assert result.view_id == TargetView(hfov_deg=45.0).view_id
    derived = undistort_log(
        jackal.path,
        dataclasses.replace(pinned, camera=None),
        episodes,
        jackal.calibration,
        None,
        tmp_path / "derived",
        source=jackal.path.name,
    )
    assert derived.view_id == default_view(load_calibration(jackal.calibration).camera).view_id != result.view_id
