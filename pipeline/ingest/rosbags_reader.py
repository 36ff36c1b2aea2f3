"""Read ROS1 bags and ROS2 logs (rosbag2 directories or bare ``.mcap``) into a :class:`RawLog`.

Uses ``rosbags.highlevel.AnyReader``, which streams chunk by chunk: memory stays bounded by the
largest chunk, whatever the log size. Image payloads are deserialised only to read their header
stamps and discarded; the video stage re-reads them by index.

Message variants understood:
- images: ``sensor_msgs/CompressedImage`` (jpeg, png), ``sensor_msgs/Image`` (raw; any encoding),
  ``foxglove_msgs/CompressedVideo`` (h264);
- ``nav_msgs/Odometry`` at any rate; ``sensor_msgs/NavSatFix`` with fix status;
- control mode: ``fleet_msgs/ControlMode`` (``mode``: 0 autonomous, 1 manual) or ``std_msgs/UInt8``.
Header stamps are used; a topic whose stamps are all zero falls back to receive times and the log
is marked ``stamp_source='receive'``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.highlevel.anyreader import AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError

from pipeline.ingest.raw import ControlStream, FrameStream, GpsStream, PoseStream, RawLog, SourceError
from pipeline.problems import Problem
from schemas.registry import DatasetDef

IMAGE_TYPES = {"sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image", "foxglove_msgs/msg/CompressedVideo"}
ROLE_TYPES = {
    "image": IMAGE_TYPES, "video": IMAGE_TYPES,
    "odom": {"nav_msgs/msg/Odometry"},
    "gps": {"sensor_msgs/msg/NavSatFix"},
    "control_mode": {"fleet_msgs/msg/ControlMode", "std_msgs/msg/UInt8"},
}
READ_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, OSError, ValueError, KeyError,
               AssertionError, EOFError, IndexError)


def _stamp_ns(msg) -> int:
    stamp = msg.timestamp if hasattr(msg, "timestamp") else msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _yaw(q) -> float:
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


def _encoding(msgtype: str, msg) -> str:
    if msgtype.endswith("CompressedVideo"):
        return str(msg.format).lower()
    if msgtype.endswith("CompressedImage"):
        fmt = str(msg.format).lower()
        return "png" if "png" in fmt else "jpeg"
    return "raw"


def select_topics(available: dict[str, str], ds: DatasetDef, source: str) -> dict[str, str]:
    """Pick the first configured topic present per role; check message types.

    ``available`` maps topic -> message type. Image (or video) and odometry are required.
    """
    chosen: dict[str, str] = {}
    for role, candidates in ds.topics.items():
        present = [t for t in candidates if t in available]
        if not present:
            continue
        topic = present[0]
        if available[topic] not in ROLE_TYPES.get(role, {available[topic]}):
            raise SourceError("wrong_schema", f"{source}: topic {topic} has type {available[topic]}, expected one of "
                              f"{sorted(ROLE_TYPES[role])}")
        chosen[role] = topic
    if "video" in chosen:
        chosen["image"] = chosen.pop("video")
    for role in ("image", "odom"):
        if role not in chosen:
            wanted = ds.topics.get(role) or ds.topics.get("video", ())
            raise SourceError("missing_topic", f"{source}: none of the {role} topics {list(wanted)} is in the log "
                              f"(topics present: {sorted(available)})")
    return chosen


def read_rosbags_log(paths: Iterable[Path], ds: DatasetDef, source: str, robot_instance: str,
                     source_sha256: str) -> RawLog:
    """Stream one log into a RawLog; raises SourceError when it cannot be used at all."""
    paths = list(paths)
    try:
        reader = AnyReader(paths)
        reader.open()
    except READ_ERRORS as exc:
        raise SourceError("unreadable", f"{source}: cannot open: {type(exc).__name__}: {exc}") from exc
    problems: list[Problem] = []
    try:
        available = {c.topic: c.msgtype for c in reader.connections}
        topics = select_topics(available, ds, source)
        by_topic = {role: [c for c in reader.connections if c.topic == topic] for role, topic in topics.items()}
        role_of = {c.id: role for role, conns in by_topic.items() for c in conns}
        cols: dict[str, list] = {role: [] for role in topics}
        encoding = ""
        frame_count = 0
        last_t = None
        try:
            for conn, recv_ns, rawdata in reader.messages(connections=[c for cs in by_topic.values() for c in cs]):
                role = role_of[conn.id]
                msg = reader.deserialize(rawdata, conn.msgtype)
                stamp = _stamp_ns(msg)
                last_t = recv_ns
                if role == "image":
                    encoding = encoding or _encoding(conn.msgtype, msg)
                    cols[role].append((stamp, recv_ns, frame_count))
                    frame_count += 1
                elif role == "odom":
                    p, tw = msg.pose.pose, msg.twist.twist
                    cols[role].append((stamp, recv_ns, p.position.x, p.position.y, _yaw(p.orientation),
                                       tw.linear.x, tw.angular.z))
                elif role == "gps":
                    cols[role].append((stamp, recv_ns, msg.latitude, msg.longitude, msg.status.status))
                elif role == "control_mode":
                    mode = msg.mode if hasattr(msg, "mode") else msg.data
                    cols[role].append((stamp if hasattr(msg, "header") else recv_ns, recv_ns, int(mode)))
        except READ_ERRORS as exc:
            problems.append(Problem("unreadable", f"{source}: reading stopped after receive time {last_t}: "
                                    f"{type(exc).__name__}: {exc}; kept the messages before it", last_t, None))
    finally:
        reader.close()
    return _assemble(cols, topics, encoding, ds, source, robot_instance, source_sha256, problems)


def _stamps_or_receive(rows: np.ndarray) -> tuple[np.ndarray, bool]:
    stamp, recv = rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64)
    if len(stamp) and not np.any(stamp):
        return recv, True
    return stamp, False


def _assemble(cols, topics, encoding, ds, source, robot_instance, source_sha256, problems) -> RawLog:
    if not cols["image"]:
        raise SourceError("missing_topic", f"{source}: image topic {topics['image']} has no messages")
    if not cols["odom"]:
        raise SourceError("missing_topic", f"{source}: odometry topic {topics['odom']} has no messages")
    img = np.array(cols["image"], dtype=np.int64)
    odo = np.array(cols["odom"], dtype=np.float64)
    odo_st = np.array([r[0] for r in cols["odom"]], dtype=np.int64)
    odo_recv = np.array([r[1] for r in cols["odom"]], dtype=np.int64)
    img_st, img_fallback = _stamps_or_receive(img)
    odo_st, odo_fallback = _stamps_or_receive(np.stack([odo_st, odo_recv], axis=1))
    fallback = img_fallback or odo_fallback
    if fallback:
        # One clock for everything: if either topic lacks header stamps, use receive times throughout.
        img_st, odo_st = img[:, 1], odo_recv
    gps = control = None
    if cols.get("gps"):
        g = cols["gps"]
        g_st = np.array([r[1] if fallback else r[0] for r in g], dtype=np.int64)
        gps = GpsStream(g_st, np.array([r[2] for r in g]), np.array([r[3] for r in g]),
                        np.array([r[4] for r in g], dtype=np.int8))
    if cols.get("control_mode"):
        c = cols["control_mode"]
        control = ControlStream(np.array([r[1] if fallback else r[0] for r in c], dtype=np.int64),
                                np.array([r[2] for r in c], dtype=np.int8))
    return RawLog(
        source=source, dataset=ds.name, robot_instance=robot_instance, source_sha256=source_sha256,
        stamp_source="receive" if fallback else "header",
        odom=PoseStream(odo_st, odo[:, 2], odo[:, 3], odo[:, 4], odo[:, 5], odo[:, 6]),
        frames=FrameStream(img_st, img[:, 2], encoding, topics["image"]),
        gps=gps, control=control, topics=dict(topics), problems=problems)
