"""Sample data: real formats that read back with rosbags and mcap, decodable H.264, determinism."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from tests.conftest import SMALL

EXPECTED_TOPICS = {
    "scand/jackal_000.bag": {
        "/camera/rgb/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        "/jackal_velocity_controller/odom": "nav_msgs/msg/Odometry",
    },
    "scand/spot_000.bag": {
        "/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        "/odom": "nav_msgs/msg/Odometry",
    },
    "sacson/sacson_000.bag": {
        "/fisheye_image/compressed": "sensor_msgs/msg/CompressedImage",
        "/odometry": "nav_msgs/msg/Odometry",
    },
}
FLEET_TOPICS = {
    "/camera/front/h264": "foxglove_msgs/msg/CompressedVideo",
    "/odom": "nav_msgs/msg/Odometry",
    "/gps/fix": "sensor_msgs/msg/NavSatFix",
    "/control_mode": "fleet_msgs/msg/ControlMode",
    "/planner/path": "nav_msgs/msg/Path",
}


def _stamp(msg) -> int:
    st = msg.timestamp if hasattr(msg, "timestamp") else msg.header.stamp
    return st.sec * 1_000_000_000 + st.nanosec


def test_all_three_source_kinds_and_truth_are_written(sample_dir: Path, sample_manifest: dict):
    datasets = {log["dataset"] for log in sample_manifest["logs"]}
    assert datasets == {"scand_jackal", "scand_spot", "sacson", "fleet"}
    for log in sample_manifest["logs"]:
        assert (sample_dir / log["path"]).exists()
        for rel in log["truth"].values():
            assert (sample_dir / rel).is_file()
        assert (sample_dir / log["calibration"]).is_file()
    assert not list(sample_dir.rglob(".*tmp*")), "no temporary files left behind"


def test_ros1_bags_read_back_with_rosbags(sample_dir: Path, sample_manifest: dict):
    for rel, topics in EXPECTED_TOPICS.items():
        log = next(x for x in sample_manifest["logs"] if x["path"] == rel)
        truth = json.loads((sample_dir / log["truth"]["meta"]).read_text())
        with AnyReader([sample_dir / rel]) as reader:
            assert {c.topic: c.msgtype for c in reader.connections} == topics
            image_topic = next(t for t in topics if "image" in t)
            stamps, recv = [], []
            for conn, t, raw in reader.messages([c for c in reader.connections if c.topic == image_topic]):
                msg = reader.deserialize(raw, conn.msgtype)
                stamps.append(_stamp(msg))
                recv.append(t)
                if len(stamps) == 1:
                    frame = cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR)
                    cam = truth["calibration"]["camera"]
                    assert frame.shape == (cam["height"], cam["width"], 3)
            assert stamps == truth["camera"]["stamp_ns"], "header stamps are the true capture times"
            latency_ms = (np.array(recv) - np.array(stamps)) / 1e6
            assert latency_ms.min() > 0 and latency_ms.std() > 1, "receive times lag stamps with jitter"
            counts = {c.topic: c.msgcount for c in reader.connections}
            assert counts == log["topics"]


def _fleet_logs(manifest: dict) -> list[dict]:
    return [x for x in manifest["logs"] if x["dataset"] == "fleet"]


def test_fleet_mcap_reads_back_with_mcap_and_rosbags(sample_dir: Path, sample_manifest: dict):
    for log in _fleet_logs(sample_manifest):
        seg = sample_dir / log["path"]
        mcap_file = next(seg.glob("*.mcap"))
        with mcap_file.open("rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            channels = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
            assert channels == FLEET_TOPICS
            assert all(c.message_encoding == "cdr" for c in summary.channels.values())
            n = 0
            for _schema, _channel, message, decoded in reader.iter_decoded_messages(topics=["/control_mode"]):
                assert decoded.mode in (0, 1)
                n += 1
            assert n == log["topics"]["/control_mode"]
        with AnyReader([seg]) as reader:
            assert {c.topic: c.msgtype for c in reader.connections} == FLEET_TOPICS
            assert {c.topic: c.msgcount for c in reader.connections} == log["topics"]


def test_fleet_h264_decodes_to_stated_size_and_rate(sample_dir: Path, sample_manifest: dict):
    log = _fleet_logs(sample_manifest)[0]
    truth = json.loads((sample_dir / log["truth"]["meta"]).read_text())
    codec = av.CodecContext.create("h264", "r")
    stamps, decoded, keyframes = [], 0, 0
    with AnyReader([sample_dir / log["path"]]) as reader:
        conns = [c for c in reader.connections if c.topic == "/camera/front/h264"]
        for conn, _t, raw in reader.messages(conns):
            msg = reader.deserialize(raw, conn.msgtype)
            assert msg.format == "h264"
            stamps.append(_stamp(msg))
            # One access unit per message: each message is one packet, no bitstream parser needed.
            for frame in codec.decode(av.Packet(bytes(msg.data))):
                assert (frame.width, frame.height) == (SMALL["width"], SMALL["height"])
                keyframes += frame.key_frame
                decoded += 1
    for frame in codec.decode(None):
        decoded += 1
    assert decoded == len(stamps) == len(truth["camera"]["stamp_ns"])
    assert keyframes >= 2
    period_ms = np.median(np.diff(stamps)) / 1e6
    assert abs(period_ms - 50) < 1.0, "20 Hz"


def _digest_tree(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_regardless_of_workers(sample_dir: Path, tmp_path: Path):
    again = tmp_path / "again"
    generate(SampleDataConfig(out=again, workers=1, **SMALL), progress=False)
    assert _digest_tree(again) == _digest_tree(sample_dir)


def test_different_seed_different_data(tmp_path: Path):
    a, b = tmp_path / "a", tmp_path / "b"
    small = dict(SMALL, minutes=0.1, width=160, height=90)
    generate(SampleDataConfig(out=a, **small), progress=False)
    generate(SampleDataConfig(out=b, **dict(small, seed=small["seed"] + 1)), progress=False)
    assert _digest_tree(a)["scand/jackal_000.bag"] != _digest_tree(b)["scand/jackal_000.bag"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleetdata.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "args, needle",
    [
        (("sample-data", "OUT", "--bogus"), "unrecognized arguments: --bogus"),
        (("sample-data", "OUT", "--minutes", "-1"), "must be > 0"),
        (("sample-data", "OUT", "--width", "321"), "even number"),
        (("no-such-command",), "invalid choice"),
    ],
)
def test_bad_arguments_give_one_line_error(args, needle):
    result = _cli(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "error" in lines[0]


def test_unwritable_output_gives_one_line_error(tmp_path: Path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = _cli("sample-data", str(blocker / "out"), "--minutes", "0.1", "--width", "64", "--height", "36")
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot write to" in lines[0] and str(blocker / "out") in lines[0]
