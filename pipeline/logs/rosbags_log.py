"""ROS 1 bags, rosbag2 directories and bare ROS 2 ``.mcap`` files, through rosbags' ``AnyReader``.

``AnyReader`` streams chunk by chunk (memory bounded by a chunk, not the log) and deserialises
with the message definitions stored in the log. See :class:`~fleetdata.pipeline.logs.reader.LogReader`.
A ``.bag`` it cannot open because of its index (cut short, damaged tail) is read record by record
by :class:`~fleetdata.pipeline.logs.ros1_chunks.Ros1ChunksLog` instead
(:func:`fleetdata.pipeline.logs.open_log` picks it).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from rosbags.highlevel import AnyReader

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogBroken, LogError
from fleetdata.pipeline.logs.messages import IMAGE_KIND, Record, ros_records
from fleetdata.pipeline.logs.reader import LogReader, message_records

# A message whose stored definition differs from what its type name promises fails on conversion.
_MESSAGE_ERRORS = READ_ERRORS + (AttributeError, TypeError)


class RosbagsLog(LogReader):
    def __init__(self, path: Path, source: str):
        self.path, self.source = Path(path), source
        try:
            self._reader = AnyReader([self.path])
            self._reader.open()
        except READ_ERRORS as exc:
            raise LogError(
                "unreadable", f"{source}: cannot open {self.path.name}: {type(exc).__name__}: {exc}"
            ) from exc
        self.topics = {c.topic: c.msgtype for c in self._reader.connections}

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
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
                raise LogBroken(
                    f"{self.source}: the log cannot be read {where}: {type(exc).__name__}: {exc}", last_recv
                ) from exc
            last_recv = recv_ns
            role = role_of[conn.topic]
            index = counts[conn.topic]
            counts[conn.topic] += 1
            kind = IMAGE_KIND.get(conn.msgtype, "raw")
            yield from message_records(
                role,
                conn.topic,
                kind,
                index,
                recv_ns,
                lambda: ros_records(
                    role, conn.msgtype, self._reader.deserialize(raw, conn.msgtype), recv_ns, index, tf_frames
                ),
                _MESSAGE_ERRORS,
                want_image,
            )

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
