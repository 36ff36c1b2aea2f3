"""Make broken copies of sample logs, the way real logs break (for fault tests)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import Reader as Ros2Reader

from fleetdata.pipeline.sample_data.messages import ros1_typestore, ros2_typestore

# (topic, receive time ns, message) -> list of (receive time ns, message) to write instead
Edit = Callable[[str, int, object], list[tuple[int, object]]]


def rewrite_ros1(src: Path, dst: Path, edit: Edit, drop_topics: tuple[str, ...] = ()) -> None:
    """Copy a ROS1 bag message by message through ``edit``."""
    store = ros1_typestore()
    with Ros1Reader(src) as reader, Ros1Writer(dst) as writer:
        out = {}
        for conn in reader.connections:
            if conn.topic not in drop_topics:
                out[conn.id] = writer.add_connection(conn.topic, conn.msgtype, typestore=store)
        for conn, recv, raw in reader.messages():
            if conn.id not in out:
                continue
            msg = store.deserialize_ros1(raw, conn.msgtype)
            for t, m in edit(conn.topic, recv, msg):
                writer.write(out[conn.id], t, store.serialize_ros1(m, conn.msgtype))


def truncate(src: Path, dst: Path, fraction: float) -> None:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])


def keyframe_messages(log_dir: Path, topic: str) -> list[int]:
    """Indices of a rosbag2 log's video messages on ``topic`` holding an IDR slice (NAL type 5),
    read from the Annex B bytes."""
    out = []
    store = ros2_typestore()
    with Ros2Reader(log_dir) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for i, (c, _, raw) in enumerate(reader.messages(connections=conns)):
            data = bytes(store.deserialize_cdr(raw, c.msgtype).data)
            starts = [k + 3 for k in range(len(data) - 3) if data[k : k + 3] == b"\x00\x00\x01"]
            if any(data[k] & 0x1F == 5 for k in starts):
                out.append(i)
    return out
