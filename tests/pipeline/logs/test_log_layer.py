"""The log layer (pipeline/logs): odometry message variants, one bad message, unusable logs, and
that no stage opens a log any other way."""

from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from fleetdata.pipeline.ingest.read_log import read_raw_log
from fleetdata.pipeline.logs import LogError, open_log
from fleetdata.pipeline.sample_data.messages import header
from fleetdata.schemas.registry import packaged_registry

JACKAL = "scand/jackal_000.bag"
ODOM = "/jackal_velocity_controller/odom"
DS = packaged_registry().datasets["scand_jackal"]


def _store():
    """ROS 1 noetic types plus tf2_msgs/TFMessage (not in rosbags' noetic store; it is in ROS 1)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return store


def _rewrite_odom(src: Path, dst: Path, msgtype: str | None, convert, topic: str = ODOM) -> None:
    """Copy a ROS1 bag with its odometry re-published as ``msgtype`` on ``topic`` via ``convert``."""
    store = _store()
    with Ros1Reader(src) as reader, Ros1Writer(dst) as writer:
        out = {}
        for c in reader.connections:
            kind = msgtype if c.topic == ODOM and msgtype else c.msgtype
            out[c.id] = (writer.add_connection(topic if c.topic == ODOM else c.topic, kind, typestore=store), kind)
        for i, (c, recv, raw) in enumerate(reader.messages()):
            conn, kind = out[c.id]
            if c.topic == ODOM:
                data = convert(store, store.deserialize_ros1(raw, c.msgtype), i)
                raw = data if isinstance(data, bytes) else store.serialize_ros1(data, kind)
            writer.write(conn, recv, raw)


def _pose_stamped(store, odom, _):
    return store.types["geometry_msgs/msg/PoseStamped"](header=odom.header, pose=odom.pose.pose)


def _pose_cov(store, odom, _):
    return store.types["geometry_msgs/msg/PoseWithCovarianceStamped"](header=odom.header, pose=odom.pose)


def _tf(store, odom, _):
    t = store.types
    p, q = odom.pose.pose.position, odom.pose.pose.orientation

    def transform(parent: str, child: str, x: float):
        return t["geometry_msgs/msg/TransformStamped"](
            header=header(store, odom.header.stamp.sec * 1_000_000_000 + odom.header.stamp.nanosec, parent),
            child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=x, y=p.y, z=0.0), rotation=q
            ),
        )

    # Another pair in the same message must not be taken for the odometry.
    return t["tf2_msgs/msg/TFMessage"](
        transforms=[transform("map", "odom", 100.0), transform("odom", "base_link", p.x)]
    )


@pytest.fixture(scope="module")
def reference(sample_dir: Path):
    return read_raw_log(sample_dir / JACKAL, DS, JACKAL, "jackal-01", "")


@pytest.mark.parametrize("variant", ["pose_stamped", "pose_with_covariance", "tf"])
def test_odometry_variants_give_the_same_poses(sample_dir: Path, tmp_path: Path, reference, variant: str):
    msgtype, convert, topic, ds = {
        "pose_stamped": ("geometry_msgs/msg/PoseStamped", _pose_stamped, ODOM, DS),
        "pose_with_covariance": ("geometry_msgs/msg/PoseWithCovarianceStamped", _pose_cov, ODOM, DS),
        "tf": (
            "tf2_msgs/msg/TFMessage",
            _tf,
            "/tf",
            dataclasses.replace(DS, topics=DS.topics | {"odom": ("/tf",)}, tf_frames=("odom", "base_link")),
        ),
    }[variant]
    bag = tmp_path / f"{variant}.bag"
    _rewrite_odom(sample_dir / JACKAL, bag, msgtype, convert, topic)
    raw = read_raw_log(bag, ds, bag.name, "jackal-01", "")
    ref = reference.odom
    assert raw.problems == [] and raw.stamp_source == "header"
    assert np.array_equal(raw.odom.stamp_ns, ref.stamp_ns)
    for name in ("x_m", "y_m", "yaw_rad"):
        assert np.array_equal(getattr(raw.odom, name), getattr(ref, name)), name
    # No twist in these types: velocities come from the poses, close to the logged twist.
    assert np.nanmedian(np.abs(raw.odom.v_mps - ref.v_mps)) < 0.05
    assert np.nanmedian(np.abs(raw.odom.w_radps - ref.w_radps)) < 0.1
    assert np.array_equal(raw.frames.index, reference.frames.index)


def test_a_tf_odometry_topic_needs_its_frame_pair(sample_dir: Path, tmp_path: Path):
    bag = tmp_path / "tf.bag"
    _rewrite_odom(sample_dir / JACKAL, bag, "tf2_msgs/msg/TFMessage", _tf, "/tf")
    ds = dataclasses.replace(DS, topics=DS.topics | {"odom": ("/tf",)})
    with pytest.raises(LogError, match="tf_frames") as err:
        read_raw_log(bag, ds, bag.name, "jackal-01", "")
    assert err.value.reason == "wrong_schema" and bag.name in err.value.detail


def test_one_undecodable_message_costs_only_itself(sample_dir: Path, tmp_path: Path, reference):
    bag = tmp_path / "one_bad.bag"
    middle = len(reference.odom.stamp_ns) // 2
    seen = {"n": 0}

    def garble(store, odom, _):
        seen["n"] += 1
        return b"\x01\x02" if seen["n"] == middle else odom

    _rewrite_odom(sample_dir / JACKAL, bag, None, garble)
    raw = read_raw_log(bag, DS, bag.name, "jackal-01", "")
    assert len(raw.odom.stamp_ns) == len(reference.odom.stamp_ns) - 1, "the rest of the log is kept"
    (problem,) = raw.problems
    assert problem.reason == "undecodable_message" and "1 message(s)" in problem.detail and bag.name in problem.detail


def test_unusable_logs_are_log_errors_naming_the_file(tmp_path: Path):
    with pytest.raises(LogError, match="missing.bag") as err:
        open_log(tmp_path / "missing.bag", "x/missing.bag", DS)
    assert err.value.reason == "unreadable"
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all" * 100)
    with pytest.raises(LogError, match="junk.bag") as err:
        open_log(junk, "x/junk.bag", DS)
    assert err.value.reason == "unreadable"


def test_no_stage_opens_a_log_but_the_log_layer():
    out = subprocess.run(
        ["git", "grep", "-n", r"AnyReader\|make_reader", "--", "pipeline", "dags", "loaders"],
        capture_output=True,
        text=True,
        check=False,
    ).stdout.splitlines()
    assert out and all(line.startswith("pipeline/logs/") for line in out), out


def test_a_bare_mcap_reads_like_its_rosbag2_directory(sample_dir: Path, tmp_path: Path):
    seg = sorted((sample_dir / "fleet").glob("*/*"))[0]
    bare = tmp_path / "bare.mcap"
    bare.write_bytes(next(seg.glob("*.mcap")).read_bytes())
    fleet = packaged_registry().datasets["fleet"]
    a = read_raw_log(seg, fleet, seg.name, seg.parent.name, "")
    b = read_raw_log(bare, fleet, bare.name, seg.parent.name, "")
    assert a.topics == b.topics and a.stamp_source == b.stamp_source == "header"
    for stream in ("odom", "frames", "gps", "control"):
        for field in dataclasses.fields(getattr(a, stream)):
            x, y = getattr(getattr(a, stream), field.name), getattr(getattr(b, stream), field.name)
            assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, (stream, field.name)


def test_a_stamp_beyond_int64_costs_only_its_message(sample_dir: Path, tmp_path: Path):
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    from fleetdata.pipeline.sample_data.messages import ros2_typestore

    seg = sorted((sample_dir / "fleet").glob("*/*"))[0]
    dst = tmp_path / "far_future"
    store = ros2_typestore()
    with Reader(seg) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        odom = 0
        for c, t, raw in reader.messages():
            odom += c.topic == "/odom"
            writer.write(conns[c.id], 2**64 - 5 if c.topic == "/odom" and odom == 500 else t, raw)
    fleet = packaged_registry().datasets["fleet"]
    clean = read_raw_log(seg, fleet, seg.name, seg.parent.name, "")
    raw = read_raw_log(dst, fleet, dst.name, seg.parent.name, "")
    assert len(raw.odom.stamp_ns) == len(clean.odom.stamp_ns) - 1
    (problem,) = raw.problems
    assert (
        problem.reason == "undecodable_message" and "outside the int64" in problem.detail and dst.name in problem.detail
    )


def test_all_nan_odometry_is_a_nan_pose_row(sample_dir: Path, tmp_path: Path):
    from fleetdata.pipeline.ingest.stage import ingest_log
    from fleetdata.schemas.sources import SourceRef
    from tests.faults import rewrite_ros1

    def nan(topic, recv, msg):
        if topic == ODOM:
            msg.pose.pose.position.x = float("nan")
        return [(recv, msg)]

    bag = tmp_path / "nan.bag"
    rewrite_ros1(sample_dir / JACKAL, bag, nan)
    registry = packaged_registry()
    result = ingest_log(
        SourceRef(bag, "nan.bag", "scand_jackal", "jackal-01", sample_dir / "calibration/jackal-01.json"),
        registry.datasets,
        registry.embodiments,
    )
    assert result.episodes.num_rows == 0
    assert [r["reason"] for r in result.quarantine.to_pylist()] == ["nan_pose"]
