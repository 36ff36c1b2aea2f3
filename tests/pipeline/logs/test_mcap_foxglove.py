"""Bare MCAP with Foxglove schemas (JSON and protobuf) through the log layer, against ground truth.

Each test writes a real MCAP file with the mcap writers: protobuf classes are built here from
descriptors with Foxglove's field numbers (no generated code, no network); JSON messages are
Foxglove's JSON (times ``{sec, nsec}``, bytes as base64). The logs hold H.264 CompressedVideo
(libx264, no B-frames) or CompressedImage JPEG / PNG stills or RawImage, PoseInFrame or
FrameTransforms odometry at 50 Hz on a known circle, and LocationFix at 5 Hz.
"""

from __future__ import annotations

import base64
import json
import math
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.writer import Writer as ProtobufWriter
from rosbags.typesys import Stores, get_typestore

from fleetdata.pipeline.ingest.read_log import read_raw_log
from fleetdata.pipeline.logs import LogError, open_log
from fleetdata.pipeline.logs.mcap_log import McapLog
from fleetdata.pipeline.logs.messages import BadMsg, GpsMsg, PoseMsg
from fleetdata.pipeline.logs.ros2_mcap import Ros2McapLog
from fleetdata.pipeline.logs.rosbags_log import RosbagsLog
from fleetdata.pipeline.video.decode import iter_frames
from fleetdata.pipeline.video.pictures import Decoded
from fleetdata.schemas.registry import DatasetDef

T0_NS = 1_700_000_000_123_456_789  # a unix time with nanoseconds, to see every digit survive
R_M, W_RADPS = 4.0, 0.5  # the robot drives a circle: speed R*W = 2 m/s, yaw rate W
POSE_HZ, GPS_HZ, CAMERA_HZ = 50, 5, 20
VIDEO_W, VIDEO_H, SQUARE = 160, 96, 16
LAT0, LON0 = 47.3769, 8.5417
F = descriptor_pb2.FieldDescriptorProto
TIMESTAMP = ".google.protobuf.Timestamp"
# Foxglove's protobuf schemas, the fields used here with Foxglove's field numbers; dependencies first.
FOXGLOVE_PROTO = {
    "Vector3": (("x", 1, F.TYPE_DOUBLE), ("y", 2, F.TYPE_DOUBLE), ("z", 3, F.TYPE_DOUBLE)),
    "Quaternion": (("x", 1, F.TYPE_DOUBLE), ("y", 2, F.TYPE_DOUBLE), ("z", 3, F.TYPE_DOUBLE), ("w", 4, F.TYPE_DOUBLE)),
    "Pose": (("position", 1, ".foxglove.Vector3"), ("orientation", 2, ".foxglove.Quaternion")),
    "PoseInFrame": (("timestamp", 1, TIMESTAMP), ("frame_id", 2, F.TYPE_STRING), ("pose", 3, ".foxglove.Pose")),
    "CompressedVideo": (
        ("timestamp", 1, TIMESTAMP),
        ("frame_id", 2, F.TYPE_STRING),
        ("data", 3, F.TYPE_BYTES),
        ("format", 4, F.TYPE_STRING),
    ),
    "LocationFix": (
        ("timestamp", 6, TIMESTAMP),
        ("frame_id", 7, F.TYPE_STRING),
        ("latitude", 1, F.TYPE_DOUBLE),
        ("longitude", 2, F.TYPE_DOUBLE),
        ("altitude", 3, F.TYPE_DOUBLE),
    ),
}


# ---- ground truth ----


def pose_truth(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(stamp ns, x m, y m, yaw rad) of ``n`` poses at POSE_HZ on the circle, starting at T0."""
    t_s = np.arange(n) / POSE_HZ
    stamp = T0_NS + np.arange(n, dtype=np.int64) * (1_000_000_000 // POSE_HZ)
    return stamp, R_M * np.sin(W_RADPS * t_s), R_M * (1 - np.cos(W_RADPS * t_s)), W_RADPS * t_s


def gps_truth(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamp ns, lat deg, lon deg) of ``n`` fixes at GPS_HZ."""
    stamp = T0_NS + 3_000_000 + np.arange(n, dtype=np.int64) * (1_000_000_000 // GPS_HZ)
    return stamp, LAT0 + 1e-5 * np.arange(n), LON0 - 2e-5 * np.arange(n)


def camera_stamps(n: int) -> np.ndarray:
    return T0_NS + 7_000_000 + np.arange(n, dtype=np.int64) * (1_000_000_000 // CAMERA_HZ)


def streams_truth(n_frames: int) -> tuple[tuple, tuple, np.ndarray]:
    """Poses, fixes and camera stamps over the ``n_frames / CAMERA_HZ`` seconds of a log."""
    duration_s = n_frames / CAMERA_HZ
    return pose_truth(int(duration_s * POSE_HZ)), gps_truth(int(duration_s * GPS_HZ)), camera_stamps(n_frames)


def recv_of(stamp_ns: int, latency_ns: int) -> int:
    """Receive (log) time: the stamp plus a transport latency, so the two clocks differ."""
    return int(stamp_ns) + latency_ns


def frame_image(i: int) -> np.ndarray:
    """Video frame ``i``: a white square moving 2 px per frame right over a dark background (BGR)."""
    image = np.full((VIDEO_H, VIDEO_W, 3), 40, np.uint8)
    image[40 : 40 + SQUARE, 2 * i : 2 * i + SQUARE] = 255
    return image


def still_image(i: int) -> np.ndarray:
    """Still ``i``: smooth colour ramps shifted per frame (compresses like a photo)."""
    yy, xx = np.mgrid[0:64, 0:96]
    return np.stack([(xx * 2 + i * 5) % 256, (yy * 3) % 256, (xx + yy + i * 11) % 256], -1).astype(np.uint8)


def h264_packets(n: int) -> list[bytes]:
    """``n`` frames through libx264 (no B-frames, keyframe every 16, SPS/PPS inline): one access
    unit per frame, in order."""
    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = VIDEO_W, VIDEO_H, "yuv420p"
    ctx.time_base, ctx.framerate = Fraction(1, CAMERA_HZ), Fraction(CAMERA_HZ, 1)
    ctx.options = {
        "preset": "ultrafast",
        "tune": "zerolatency",
        "x264-params": "keyint=16:min-keyint=16:scenecut=0:bframes=0:repeat-headers=1",
    }
    packets = []
    for i in range(n):
        frame = av.VideoFrame.from_ndarray(frame_image(i), format="bgr24").reformat(format="yuv420p")
        frame.pts = i
        packets += [bytes(p) for p in ctx.encode(frame)]
    packets += [bytes(p) for p in ctx.encode(None)]
    assert len(packets) == n
    return packets


def dataset(**topics: tuple[str, ...]) -> DatasetDef:
    return DatasetDef(
        name="foxglove_test",
        id=1000,
        adapter="ros2_mcap",
        embodiment="test_robot",
        topics=topics,
        tf_frames=("odom", "base_link"),
    )


def read(path: Path, ds: DatasetDef):
    return read_raw_log(path, ds, "fleet/" + path.name, "robot_1", "0" * 64)


# ---- protobuf ----


def _proto_file(name: str, fields) -> descriptor_pb2.FileDescriptorProto:
    """foxglove/<name>.proto holding message foxglove.<name> with ``fields`` (name, number, type)."""
    fd = descriptor_pb2.FileDescriptorProto(name=f"foxglove/{name}.proto", package="foxglove", syntax="proto3")
    msg = fd.message_type.add(name=name)
    for field_name, number, kind in fields:
        field = msg.field.add(name=field_name, number=number, label=F.LABEL_OPTIONAL)
        if isinstance(kind, str):
            field.type, field.type_name = F.TYPE_MESSAGE, kind
            dep = "google/protobuf/timestamp.proto" if kind == TIMESTAMP else f"foxglove/{kind.split('.')[-1]}.proto"
            if dep not in fd.dependency:
                fd.dependency.append(dep)
        else:
            field.type = kind
    return fd


def foxglove_classes() -> dict[str, type]:
    """Message classes foxglove.<name> from descriptors built here, in their own pool."""
    pool = descriptor_pool.DescriptorPool()
    timestamp = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(timestamp)
    pool.Add(timestamp)
    for name, fields in FOXGLOVE_PROTO.items():
        pool.Add(_proto_file(name, fields))
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"foxglove.{name}")) for name in FOXGLOVE_PROTO
    }


def _pb_stamp(msg, stamp_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(stamp_ns), 1_000_000_000)


def write_protobuf_log(path: Path, n_frames: int = 64) -> dict:
    """Video + PoseInFrame + LocationFix over n_frames / CAMERA_HZ seconds; returns the truth."""
    pb = foxglove_classes()
    poses, fixes, cams = streams_truth(n_frames)
    out = []
    for stamp, packet in zip(cams, h264_packets(n_frames)):
        msg = pb["CompressedVideo"](frame_id="camera", data=packet, format="h264")
        _pb_stamp(msg, stamp)
        out.append((recv_of(stamp, 30_000_000), "/camera/h264", msg))
    for stamp, x, y, yaw in zip(*poses):
        msg = pb["PoseInFrame"](frame_id="odom")
        _pb_stamp(msg, stamp)
        msg.pose.position.x, msg.pose.position.y = x, y
        msg.pose.orientation.z, msg.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        out.append((recv_of(stamp, 2_000_000), "/odom/pose", msg))
    for stamp, lat, lon in zip(*fixes):
        msg = pb["LocationFix"](frame_id="gps", latitude=lat, longitude=lon, altitude=400.0)
        _pb_stamp(msg, stamp)
        out.append((recv_of(stamp, 5_000_000), "/gps/fix", msg))
    with path.open("wb") as fh, ProtobufWriter(fh) as writer:
        for log_time, topic, msg in sorted(out, key=lambda m: m[0]):
            writer.write_message(topic, msg, log_time=log_time, publish_time=log_time)
    return {"poses": poses, "fixes": fixes, "camera": cams}


# ---- JSON ----


def _json_stamp(stamp_ns: int) -> dict:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def write_json_log(path: Path, messages: list[tuple[int, str, str, dict | bytes]], chunk_size: int = 1 << 20) -> None:
    """``messages``: (log time ns, topic, schema name, JSON body or raw bytes), written in log-time order."""
    with path.open("wb") as fh:
        writer = Writer(fh, chunk_size=chunk_size)
        writer.start()
        channels: dict[str, int] = {}
        for log_time, topic, schema, body in sorted(messages, key=lambda m: m[0]):
            if topic not in channels:
                schema_id = writer.register_schema(
                    schema, "jsonschema", json.dumps({"title": schema, "type": "object"}).encode()
                )
                channels[topic] = writer.register_channel(topic, "json", schema_id)
            data = body if isinstance(body, bytes) else json.dumps(body).encode()
            writer.add_message(channels[topic], log_time, data, log_time)
        writer.finish()


def _transform(stamp_ns: int, parent: str, child: str, x: float, y: float, yaw: float) -> dict:
    return {
        "timestamp": _json_stamp(stamp_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": x, "y": y, "z": 0.0},
        "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
    }


def json_stills_log(n_frames: int = 20, png_at: int = 3) -> tuple[list, dict]:
    """Messages of a JSON log: CompressedImage stills (JPEG, one PNG), FrameTransforms (the
    odom -> base_link truth beside a map -> odom transform), LocationFix with a NaN and a null fix."""
    poses, fixes, cams = streams_truth(n_frames)
    stills = [cv2.imencode(".png" if i == png_at else ".jpg", still_image(i))[1].tobytes() for i in range(n_frames)]
    out = [
        (
            recv_of(s, 30_000_000),
            "/camera/jpeg",
            "foxglove.CompressedImage",
            {
                "timestamp": _json_stamp(s),
                "frame_id": "camera",
                "format": "jpeg",
                "data": base64.b64encode(data).decode(),
            },
        )
        for s, data in zip(cams, stills)
    ]
    out += [
        (
            recv_of(s, 2_000_000),
            "/tf",
            "foxglove.FrameTransforms",
            {
                "transforms": [
                    _transform(s, "map", "odom", 100.0, -50.0, 1.0),
                    _transform(s, "odom", "base_link", x, y, yaw),
                ]
            },
        )
        for s, x, y, yaw in zip(*poses)
    ]
    lat = fixes[1].copy()
    lat[2] = np.nan
    lats: list = lat.tolist()
    lats[4] = None  # JSON has no NaN: writers that follow the spec put null
    out += [
        (
            recv_of(s, 5_000_000),
            "/gps/fix",
            "foxglove.LocationFix",
            {"timestamp": _json_stamp(s), "frame_id": "gps", "latitude": la, "longitude": lo, "altitude": 400.0},
        )
        for s, la, lo in zip(fixes[0], lats, fixes[2])
    ]
    return out, {"poses": poses, "fixes": fixes, "camera": cams, "stills": stills}


# ---- tests ----


@pytest.fixture(scope="module")
def protobuf_log(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("protobuf") / "phone.mcap"
    return path, write_protobuf_log(path)


def test_protobuf_video_pose_gps(protobuf_log):
    path, truth = protobuf_log
    ds = dataset(video=("/camera/h264",), odom=("/odom/pose",), gps=("/gps/fix",))
    with open_log(path, "fleet/phone.mcap", ds) as log:
        assert isinstance(log, McapLog)
        assert log.topics == {
            "/camera/h264": "foxglove.CompressedVideo",
            "/odom/pose": "foxglove.PoseInFrame",
            "/gps/fix": "foxglove.LocationFix",
        }
    raw = read(path, ds)
    assert raw.problems == [] and raw.stamp_source == "header"
    np.testing.assert_array_equal(raw.frames.stamp_ns, truth["camera"])
    np.testing.assert_array_equal(raw.frames.index, np.arange(64))
    stamp, x, y, yaw = truth["poses"]
    np.testing.assert_array_equal(raw.odom.stamp_ns, stamp)
    np.testing.assert_array_equal(raw.odom.x_m, x)
    np.testing.assert_array_equal(raw.odom.y_m, y)
    np.testing.assert_allclose(raw.odom.yaw_rad, yaw, atol=1e-12)  # through a quaternion and back
    # Velocities derived from the poses (PoseInFrame has none): central differences on the circle.
    np.testing.assert_allclose(raw.odom.v_mps[1:-1], R_M * W_RADPS, rtol=1e-4)
    np.testing.assert_allclose(raw.odom.w_radps[1:-1], W_RADPS, rtol=1e-9)
    np.testing.assert_array_equal(raw.gps.stamp_ns, truth["fixes"][0])
    np.testing.assert_array_equal(raw.gps.lat_deg, truth["fixes"][1])
    np.testing.assert_array_equal(raw.gps.lon_deg, truth["fixes"][2])
    assert (raw.gps.status == 0).all()


def test_protobuf_video_decodes_every_frame(protobuf_log):
    path, truth = protobuf_log
    ds = dataset(video=("/camera/h264",), odom=("/odom/pose",))
    with open_log(path, "fleet/phone.mcap", ds) as log:
        frames = list(iter_frames(log, "/camera/h264", np.arange(64)))
    assert [f.index for f in frames] == list(range(64))
    assert all(isinstance(f, Decoded) and f.layout == "yuv420" and f.size == (VIDEO_W, VIDEO_H) for f in frames)
    np.testing.assert_array_equal([f.stamp_ns for f in frames], truth["camera"])
    for f in frames:  # frame i shows the square where frame_image(i) drew it
        bright = np.flatnonzero(f.planes[0][40 : 40 + SQUARE].mean(axis=0) > 128)
        assert abs(bright.mean() - (2 * f.index + (SQUARE - 1) / 2)) <= 1.0


def test_json_stills_tf_gps(tmp_path):
    path = tmp_path / "agent.mcap"
    messages, truth = json_stills_log()
    write_json_log(path, messages)
    ds = dataset(image=("/camera/jpeg",), odom=("/tf",), gps=("/gps/fix",))
    raw = read(path, ds)
    assert raw.problems == [] and raw.stamp_source == "header"
    np.testing.assert_array_equal(raw.frames.stamp_ns, truth["camera"])
    stamp, x, y, yaw = truth["poses"]
    np.testing.assert_array_equal(raw.odom.stamp_ns, stamp)  # only the odom -> base_link transforms
    np.testing.assert_array_equal(raw.odom.x_m, x)
    np.testing.assert_array_equal(raw.odom.y_m, y)
    np.testing.assert_allclose(raw.odom.yaw_rad, yaw, atol=1e-12)
    np.testing.assert_allclose(raw.odom.v_mps[1:-1], R_M * W_RADPS, rtol=1e-4)
    np.testing.assert_array_equal(raw.gps.stamp_ns, truth["fixes"][0])
    np.testing.assert_array_equal(raw.gps.status, [0, 0, -1, 0, -1])
    np.testing.assert_array_equal(raw.gps.lon_deg, truth["fixes"][2])

    wanted = np.arange(0, 20, 2)
    wanted[1] = 3  # the PNG
    with open_log(path, "fleet/agent.mcap", ds) as log:
        frames = list(iter_frames(log, "/camera/jpeg", wanted))
    assert [f.index for f in frames] == wanted.tolist()
    for f in frames:
        expected = cv2.imdecode(np.frombuffer(truth["stills"][f.index], np.uint8), cv2.IMREAD_COLOR)
        assert isinstance(f, Decoded) and f.layout == "bgr"
        np.testing.assert_array_equal(f.planes[0], expected)
        assert f.stamp_ns == truth["camera"][f.index]


def test_json_raw_images_decode_like_ros_images(tmp_path):
    path = tmp_path / "raw.mcap"
    cams = camera_stamps(3)
    step = 96 * 3 + 8  # rows padded, as some drivers do
    padded = [np.zeros((64, step), np.uint8) for _ in range(3)]
    for i, rows in enumerate(padded):
        rows[:, : 96 * 3] = still_image(i)[..., ::-1].reshape(64, -1)  # RGB
    messages = [
        (
            recv_of(s, 1_000_000),
            "/camera/raw",
            "foxglove.RawImage",
            {
                "timestamp": _json_stamp(s),
                "frame_id": "camera",
                "width": 96,
                "height": 64,
                "encoding": "rgb8",
                "step": step,
                "data": base64.b64encode(rows.tobytes()).decode(),
            },
        )
        for s, rows in zip(cams, padded)
    ]
    write_json_log(path, messages)
    with McapLog(path, "fleet/raw.mcap") as log:
        frames = list(iter_frames(log, "/camera/raw", np.arange(3)))
    for f in frames:
        assert isinstance(f, Decoded) and f.layout == "rgb" and f.stamp_ns == cams[f.index]
        np.testing.assert_array_equal(f.planes[0], still_image(f.index)[..., ::-1])


def test_truncated_file_keeps_what_came_before(tmp_path):
    full, cut = tmp_path / "full.mcap", tmp_path / "cut.mcap"
    messages, truth = json_stills_log(n_frames=40)
    write_json_log(full, messages, chunk_size=8 << 10)
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    # Ground truth from the intact file's chunk index: the chunks that end before the cut survive.
    with full.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    last_ns = max(c.message_end_time for c in chunks if c.chunk_start_offset + c.chunk_length <= len(data) * 0.6)
    kept_poses = int(np.sum(recv_of(0, 2_000_000) + truth["poses"][0] <= last_ns))
    kept_frames = int(np.sum(recv_of(0, 30_000_000) + truth["camera"] <= last_ns))
    assert len(chunks) > 10 and 0 < kept_poses < len(truth["poses"][0])

    ds = dataset(image=("/camera/jpeg",), odom=("/tf",), gps=("/gps/fix",))
    intact = read(full, ds)  # chunk by chunk through the index
    assert intact.problems == [] and len(intact.odom.x_m) == len(truth["poses"][0]) and len(intact.frames.index) == 40
    raw = read(cut, ds)
    assert [p.reason for p in raw.problems] == ["unreadable"]
    assert "cut.mcap bytes" in raw.problems[0].detail and "the file ends there" in raw.problems[0].detail
    np.testing.assert_array_equal(raw.odom.stamp_ns, truth["poses"][0][:kept_poses])
    np.testing.assert_array_equal(raw.odom.x_m, truth["poses"][1][:kept_poses])
    assert len(raw.frames.stamp_ns) == kept_frames

    with open_log(cut, "fleet/cut.mcap", ds) as log:  # the cut chunk is read past, not a break
        records = list(log.read({"odom": "/tf"}, tf_frames=ds.tf_frames))
        (damage,) = log.damage()
    assert len(records) == kept_poses and damage.reason == "unreadable"


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all " * 20, b"\x89MCAP0\r\n" + b"\x00" * 3])
def test_not_mcap_is_unreadable_naming_the_file(tmp_path, content):
    path = tmp_path / "bogus.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError) as err:
        open_log(path, "fleet/bogus.mcap", dataset(image=("/camera",), odom=("/odom",)))
    assert err.value.reason == "unreadable" and "bogus.mcap" in err.value.detail


def test_one_corrupt_json_message_costs_only_itself(tmp_path):
    path = tmp_path / "agent.mcap"
    messages, truth = json_stills_log()
    tf_at = [i for i, m in enumerate(messages) if m[1] == "/tf"]
    log_time, topic, schema, _body = messages[tf_at[7]]
    messages[tf_at[7]] = (log_time, topic, schema, b'{"transforms": [{"timestamp": {"sec": 1,')
    write_json_log(path, messages)
    raw = read(path, dataset(image=("/camera/jpeg",), odom=("/tf",)))
    assert [p.reason for p in raw.problems] == ["undecodable_message"]
    assert "1 message(s) of /tf skipped" in raw.problems[0].detail and "message 7 of /tf" in raw.problems[0].detail
    keep = np.arange(len(truth["poses"][0])) != 7
    np.testing.assert_array_equal(raw.odom.stamp_ns, truth["poses"][0][keep])
    np.testing.assert_array_equal(raw.odom.x_m, truth["poses"][1][keep])
    assert len(raw.frames.stamp_ns) == 20


# ---- ROS 2 channels: all of them -> rosbags; beside Foxglove ones -> this reader ----


def _ros2_poses(writer: Writer, store, n: int) -> None:
    """Register a ROS 2 PoseStamped channel /pose_ros on ``writer`` and write ``n`` poses on it."""
    typename = "geometry_msgs/msg/PoseStamped"
    schema_id = writer.register_schema(typename, "ros2msg", store.generate_msgdef(typename, ros_version=2)[0].encode())
    channel = writer.register_channel("/pose_ros", "cdr", schema_id)
    t = store.types
    for stamp, x, y, yaw in zip(*pose_truth(n)):
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        time = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        header = t["std_msgs/msg/Header"](stamp=time, frame_id="odom")
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        )
        data = bytes(store.serialize_cdr(t[typename](header=header, pose=pose), typename))
        writer.add_message(channel, recv_of(stamp, 1_000), data, recv_of(stamp, 1_000))


def write_ros2_log(path: Path, with_foxglove_fix: bool) -> None:
    store = get_typestore(Stores.ROS2_HUMBLE)
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2")
        _ros2_poses(writer, store, 50)
        if with_foxglove_fix:
            fix = writer.register_channel(
                "/gps/fix",
                "json",
                writer.register_schema("foxglove.LocationFix", "jsonschema", b'{"title": "foxglove.LocationFix"}'),
            )
            for s, lat, lon in zip(*gps_truth(5)):
                body = {"timestamp": _json_stamp(s), "frame_id": "gps", "latitude": lat, "longitude": lon}
                writer.add_message(fix, int(s), json.dumps(body).encode(), int(s))
        writer.finish()


def test_all_ros2_mcap_goes_to_the_ros2_reader_and_reads_as_rosbags_does(tmp_path):
    path = tmp_path / "ros2.mcap"
    write_ros2_log(path, with_foxglove_fix=False)
    with open_log(path, "fleet/ros2.mcap", dataset(odom=("/pose_ros",))) as log:
        assert isinstance(log, Ros2McapLog)
        assert log.topics == {"/pose_ros": "geometry_msgs/msg/PoseStamped"}
        ours = list(log.read({"odom": "/pose_ros"}))
    with RosbagsLog(path, "fleet/ros2.mcap") as log:  # rosbags' AnyReader, which read these before
        theirs = list(log.read({"odom": "/pose_ros"}))
    assert len(ours) == 50 and ours == theirs


def test_ros2_channels_beside_foxglove_ones(tmp_path):
    path = tmp_path / "mixed.mcap"
    write_ros2_log(path, with_foxglove_fix=True)
    with open_log(path, "fleet/mixed.mcap", dataset(odom=("/pose_ros",), gps=("/gps/fix",))) as log:
        assert isinstance(log, McapLog)
        records = list(log.read({"odom": "/pose_ros", "gps": "/gps/fix"}))
    assert not any(isinstance(r, BadMsg) for _, r in records)
    poses = [r for _, r in records if isinstance(r, PoseMsg)]
    fixes = [r for _, r in records if isinstance(r, GpsMsg)]
    stamp, x, y, yaw = pose_truth(50)
    np.testing.assert_array_equal([p.header_ns for p in poses], stamp)
    np.testing.assert_array_equal([p.x_m for p in poses], x)
    np.testing.assert_allclose([p.yaw_rad for p in poses], yaw, atol=1e-12)
    np.testing.assert_array_equal([g.lat_deg for g in fixes], gps_truth(5)[1])
    assert [g.status for g in fixes] == [0] * 5
