"""ROS 1 bags, rosbag2 directories and bare ROS 2 ``.mcap`` files, through rosbags' ``AnyReader``.

``AnyReader`` streams chunk by chunk (memory bounded by a chunk, not the log) and deserialises
with the message definitions stored in the log. See :class:`~pipeline.logs.reader.LogReader`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from rosbags.highlevel import AnyReader

from pipeline.logs.errors import READ_ERRORS, LogBroken, LogError
from pipeline.logs.messages import (
    IMAGE_KIND, BadMsg, ImageMsg, Record, control_msg, gps_msg, image_msg, plan_msg, pose_msgs,
)
from pipeline.logs.reader import LogReader

# A message whose stored definition differs from what its type name promises fails on conversion.
_MESSAGE_ERRORS = READ_ERRORS + (AttributeError, TypeError)


def _records(role: str, msgtype: str, msg, recv_ns: int, index: int,
             tf_frames: tuple[str, str] | None) -> list[Record]:
    if role == "image":
        return [image_msg(index, recv_ns, msgtype, msg)]
    if role == "odom":
        return list(pose_msgs(msgtype, msg, recv_ns, tf_frames))
    if role == "gps":
        return [gps_msg(msg, recv_ns)]
    if role == "control_mode":
        return [control_msg(msg, recv_ns)]
    return [plan_msg(msg, recv_ns)]


class RosbagsLog(LogReader):
    def __init__(self, path: Path, source: str):
        self.path, self.source = Path(path), source
        try:
            self._reader = AnyReader([self.path])
            self._reader.open()
        except READ_ERRORS as exc:
            raise LogError("unreadable", f"{source}: cannot open {self.path.name}: {type(exc).__name__}: {exc}"
                           ) from exc
        self.topics = {c.topic: c.msgtype for c in self._reader.connections}

    def read(self, roles: Mapping[str, str], want_image: Callable[[int], bool] | None = None,
             tf_frames: tuple[str, str] | None = None) -> Iterator[tuple[str, Record]]:
        role_of = {topic: role for role, topic in roles.items()}
        conns = [c for c in self._reader.connections if c.topic in role_of]
        counts = dict.fromkeys(role_of, 0)
        messages = self._reader.messages(connections=conns)
        last_recv = None
        while True:
            try:
                conn, recv_ns, raw = next(messages)
            except StopIteration:
                return
            except READ_ERRORS as exc:
                where = "before the first message" if last_recv is None else f"after receive time {last_recv}"
                raise LogBroken(f"{self.source}: the log cannot be read {where}: {type(exc).__name__}: {exc}",
                                last_recv) from exc
            last_recv = recv_ns
            role = role_of[conn.topic]
            index = counts[conn.topic]
            counts[conn.topic] += 1
            if (role == "image" and want_image is not None and IMAGE_KIND.get(conn.msgtype) != "video"
                    and not want_image(index)):
                yield role, ImageMsg(index, 0, recv_ns, IMAGE_KIND.get(conn.msgtype, "raw"), "")
                continue
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
                records = _records(role, conn.msgtype, msg, recv_ns, index, tf_frames)
            except _MESSAGE_ERRORS as exc:
                yield role, BadMsg(role, index, recv_ns, f"message {index} of {conn.topic} does not deserialise "
                                   f"({type(exc).__name__}: {exc})")
                continue
            for record in records:
                yield role, record

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
