"""ROS 1 bags, rosbag2 directories and bare ROS 2 ``.mcap`` files, through rosbags' ``AnyReader``.

``AnyReader`` streams chunk by chunk (memory bounded by a chunk, not the log) and deserialises
with the message definitions stored in the log. See :class:`~fleetdata.pipeline.logs.reader.LogReader`.
A ``.bag`` it cannot open because of its index (cut short, damaged tail) is read record by record
by :class:`~fleetdata.pipeline.logs.ros1_chunks.Ros1ChunksLog` instead
(:func:`fleetdata.pipeline.logs.open_log` picks it). rosbag2 directories stored in MCAP, and bare
ROS 2 ``.mcap`` files, are read by :class:`~fleetdata.pipeline.logs.ros2_mcap.Ros2McapLog`; this
reader keeps ROS 1 bags and ``.db3`` directories.

Order: a ROS 1 bag's messages come in FILE order (chunk after chunk, records in stored order),
from rosbags' own index sorted by (chunk, offset): rosbags' ``messages()`` merges its per-connection
indexes by receive time and has no file-order option, so one message with an absurd receive time
would move far from where it was recorded. A ``.db3`` directory comes in rosbags' (timestamp) order.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping
from io import BytesIO
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1.reader import Header, RecordType, read_bytes, read_uint32

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogBroken, LogError
from fleetdata.pipeline.logs.messages import IMAGE_KIND, Record, ros_records
from fleetdata.pipeline.logs.reader import LogReader, message_records, nonempty

# A message whose stored definition differs from what its type name promises fails on conversion.
_MESSAGE_ERRORS = READ_ERRORS + (AttributeError, TypeError)


def ros1_file_order(reader: Ros1Reader, conns: list[Connection]) -> Iterator[tuple[Connection, int, bytes]]:
    """``(connection, receive ns, raw)`` of ``conns`` in file order, through an open rosbags bag
    reader's index: what its ``messages()`` reads, in (chunk position, offset) order instead of
    receive-time order (the record parsing below is rosbags' own, one chunk decompressed at a time)."""
    bio = reader.bio
    assert bio is not None  # an open reader's file
    entries = sorted(
        ((e.chunk_pos, e.offset, e.time, c) for c in conns for e in reader.indexes[c.id]), key=lambda t: t[:2]
    )
    at, chunk = None, BytesIO()  # the first entry reads its chunk (at is None)
    for chunk_pos, offset, time, conn in entries:
        if chunk_pos != at:
            head = reader.chunks[chunk_pos]
            bio.seek(head.datapos)
            at, chunk = chunk_pos, BytesIO(head.decompressor(read_bytes(bio, head.datasize)))
        chunk.seek(offset)
        while (header := Header.read(chunk)).get_uint8("op") == RecordType.CONNECTION:
            chunk.seek(read_uint32(chunk), os.SEEK_CUR)
        if header.get_uint8("op") != RecordType.MSGDATA:
            raise ValueError(f"the bag index points at a record that is not a message (chunk at byte {chunk_pos})")
        yield conn, time, read_bytes(chunk, read_uint32(chunk))


class RosbagsLog(LogReader):
    def __init__(self, path: Path, source: str):
        self.path, self.source = Path(path), source
        try:
            self._reader: AnyReader | None = AnyReader([self.path])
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
        reader = self._reader
        assert reader is not None, "read() after close()"
        role_of = {topic: role for role, topic in roles.items()}
        conns = [c for c in reader.connections if c.topic in role_of]
        counts = dict.fromkeys(role_of, 0)
        messages: Iterator[tuple[Connection, int, bytes]]
        if reader.is2:
            messages = reader.messages(connections=conns)
        else:
            bag = reader.readers[0]
            assert isinstance(bag, Ros1Reader)  # AnyReader reads ROS 1 bags when not is2
            messages = ros1_file_order(bag, conns)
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
                    role, conn.msgtype, reader.deserialize(nonempty(raw), conn.msgtype), recv_ns, index, tf_frames
                ),
                _MESSAGE_ERRORS,
                want_image,
            )

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
