"""Bare ``.mcap`` files written with Foxglove's own schemas (JSON or protobuf), through the mcap library.

Channels read (message encoding / schema encoding): ``json`` / ``jsonschema`` (bytes fields are
base64 text), ``protobuf`` / ``protobuf`` (a FileDescriptorSet, decoded by mcap-protobuf-support),
and ``cdr`` / ``ros2msg`` (ROS 2 channels in the same file, decoded by mcap-ros2-support into the
ROS types of :mod:`fleetdata.pipeline.logs.messages`). ``topics`` maps topic -> schema name
(``foxglove.CompressedVideo``, ``sensor_msgs/msg/NavSatFix``); a channel in any other encoding is
listed as ``"<schema name> [<message>/<schema encoding>]"``, a type no role accepts, so picking it
is ``wrong_schema``.

Foxglove schemas and the records they give (stamps: ``header_ns`` = the message's ``timestamp``
in ns, ``google.protobuf.Timestamp`` or JSON ``{sec, nsec}``; ``recv_ns`` = the record's
``log_time``):

| schema | record |
|---|---|
| ``foxglove.CompressedVideo`` | ``ImageMsg`` kind video, encoding = ``format`` (h264, h265) |
| ``foxglove.CompressedImage`` | ``ImageMsg`` kind compressed, jpeg / png read from the bytes |
| ``foxglove.RawImage`` | ``ImageMsg`` kind raw, ``data`` a :class:`RawPixels` (what ``decode_raw`` reads) |
| ``foxglove.PoseInFrame`` | ``PoseMsg`` in ``frame_id``, no velocities |
| ``foxglove.FrameTransform`` / ``FrameTransforms`` | ``PoseMsg`` per transform of the dataset's ``tf_frames`` (parent, child) |
| ``foxglove.LocationFix`` | ``GpsMsg``, status 0 (the schema has no fix status), -1 where lat or lon is NaN / null |

Reading is in file order, one chunk in memory at a time: with a summary, the chunk index in offset
order, skipping chunks that hold none of the wanted channels (mcap's own seeking reader, asked for
file order, reads every chunk before yielding the first message); without one (a truncated file,
or a writer that wrote none), one linear pass. Chunk CRCs are checked: a damaged or truncated
chunk breaks the log off (:class:`~fleetdata.pipeline.logs.errors.LogBroken`) after every message before it.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import IO, Any

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogBroken, LogError
from fleetdata.pipeline.logs.messages import (
    FOXGLOVE_COMPRESSED_TYPE,
    FOXGLOVE_POSE_TYPE,
    FOXGLOVE_RAW_TYPE,
    FOXGLOVE_TFS_TYPE,
    FOXGLOVE_VIDEO_TYPE,
    IMAGE_KIND,
    GpsMsg,
    ImageMsg,
    PoseMsg,
    Record,
    ros_records,
    still_encoding,
    yaw_of,
)
from fleetdata.pipeline.logs.reader import LogReader, message_records

# (message encoding, schema encoding) pairs this reader decodes; ROS 2 ones rosbags reads as well.
DECODED = {("json", "jsonschema"), ("protobuf", "protobuf"), ("cdr", "ros2msg")}
ROS2_SCHEMAS = {"ros2msg", "ros2idl"}
# What the mcap library and its decompressors raise for damaged bytes (lz4 raises RuntimeError).
CONTAINER_ERRORS = READ_ERRORS + (McapError, zstandard.ZstdError, RuntimeError)
# A message whose bytes or fields do not fit its schema fails on decoding or conversion.
MESSAGE_ERRORS = CONTAINER_ERRORS + (DecodeError, AttributeError, TypeError)
CHUNK_RECORD_OFFSET = 1 + 8  # a record's opcode byte and length before its body
KIND = {**IMAGE_KIND, FOXGLOVE_VIDEO_TYPE: "video", FOXGLOVE_COMPRESSED_TYPE: "compressed", FOXGLOVE_RAW_TYPE: "raw"}


@dataclass(frozen=True, eq=False)
class RawPixels:
    """A ``foxglove.RawImage`` in the shape of a ROS ``sensor_msgs/Image`` (what
    :func:`fleetdata.pipeline.video.raw_image.decode_raw` reads): sizes in pixels, ``step`` bytes per row,
    ``data`` the uint8 buffer. Foxglove's raw images carry no byte-order flag: little-endian."""

    encoding: str
    width: int
    height: int
    step: int
    data: np.ndarray
    is_bigendian: bool = False


@dataclass(frozen=True)
class _Listing:
    """The file's channels and schemas by id; ``summary`` None when it has no usable summary."""

    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    summary: Summary | None


def _summary(reader: SeekingReader) -> Summary | None:
    """The summary section when it is there, readable and lists the channels; else None."""
    try:
        summary = reader.get_summary()
    except CONTAINER_ERRORS:  # a truncated file ends mid-record where the footer should be
        return None
    return summary if summary is not None and summary.channels else None


def _scanned(stream: IO[bytes]) -> tuple[dict[int, Channel], dict[int, Schema]]:
    """The channel and schema records readable from the start of the file: a full pass, for files
    without a summary. A damaged tail ends the scan; :meth:`McapLog.read` reports it."""
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    stream.seek(0)
    try:
        for record in StreamReader(stream, skip_magic=False).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
    except CONTAINER_ERRORS:
        pass
    return channels, schemas


def _listing(stream: IO[bytes]) -> _Listing:
    """Channels and schemas from the summary, else from a scan. Raises for a file that is not
    MCAP (bad magic) or whose header record does not read."""
    reader = SeekingReader(stream)  # checks the magic
    reader.get_header()
    summary = _summary(reader)
    if summary is not None:
        return _Listing(summary.channels, summary.schemas, summary)
    return _Listing(*_scanned(stream), None)


def _indexed(stream: IO[bytes], summary: Summary, channel_ids: set[int]) -> Iterator[tuple[Channel, Message]]:
    """The messages of ``channel_ids`` chunk by chunk in file order, from the chunk index."""
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if index.message_index_offsets and not channel_ids & index.message_index_offsets.keys():
            continue
        stream.seek(index.chunk_start_offset + CHUNK_RECORD_OFFSET)
        for record in breakup_chunk(Chunk.read(ReadDataStream(stream)), validate_crc=True):
            if isinstance(record, Message) and record.channel_id in channel_ids:
                yield summary.channels[record.channel_id], record


def _linear(stream: IO[bytes], topics: Iterable[str]) -> Iterator[tuple[Channel, Message]]:
    """The messages of ``topics`` in one pass from the start of the file."""
    stream.seek(0)
    for _schema, channel, message in NonSeekingReader(stream, validate_crcs=True).iter_messages(
        topics=list(topics), log_time_order=False
    ):
        yield channel, message


def _type_name(channel: Channel, schema: Schema | None) -> str:
    """The channel's message type as ``topics`` reports it (see the module docstring)."""
    if schema is None:
        return f"[{channel.message_encoding}/no schema]"
    if (channel.message_encoding, schema.encoding) in DECODED:
        return schema.name
    return f"{schema.name} [{channel.message_encoding}/{schema.encoding}]"


def _is_ros2(channel: Channel, schema: Schema | None) -> bool:
    return channel.message_encoding == "cdr" and schema is not None and schema.encoding in ROS2_SCHEMAS


def _json_message(data: bytes) -> SimpleNamespace:
    """A JSON message as nested attributes (what the field access below expects of protobuf too)."""
    return json.loads(data, object_hook=lambda fields: SimpleNamespace(**fields))


class _Decoders:
    """bytes -> message per channel, made at the channel's first message and kept (a schema that
    does not build is kept as its cause: every message of the channel fails with it)."""

    def __init__(self, schemas: Mapping[int, Schema]):
        self._schemas = schemas
        self._made: dict[int, Callable[[bytes], Any] | str] = {}
        self._protobuf, self._ros2 = ProtobufDecoders(), Ros2Decoders()

    def decode(self, channel: Channel, data: bytes):
        made = self._made.get(channel.id)
        if made is None:
            try:
                made = self._make(channel)
            except MESSAGE_ERRORS as exc:
                made = f"the channel's schema gives no decoder ({type(exc).__name__}: {exc})"
            self._made[channel.id] = made
        if isinstance(made, str):
            raise McapError(made)  # a fresh error each time: re-raising one would grow its traceback
        return made(data)

    def _make(self, channel: Channel) -> Callable[[bytes], Any]:
        if channel.message_encoding == "json":
            return _json_message
        schema = self._schemas.get(channel.schema_id)
        factory = {"protobuf": self._protobuf, "cdr": self._ros2}.get(channel.message_encoding)
        decoder = factory.decoder_for(channel.message_encoding, schema) if factory else None
        if decoder is None:
            raise McapError(
                f"no decoder for message encoding {channel.message_encoding!r} with schema encoding "
                f"{schema.encoding if schema else None!r}"
            )
        return decoder


def _stamp_ns(t) -> int:
    """A Foxglove time as integer ns: protobuf ``Timestamp`` (seconds, nanos) or JSON ``{sec, nsec}``."""
    if hasattr(t, "seconds"):
        return int(t.seconds) * 1_000_000_000 + int(t.nanos)
    return int(t.sec) * 1_000_000_000 + int(t.nsec)


def _payload(data) -> bytes:
    """A ``bytes`` field: protobuf bytes, or base64 text in JSON."""
    return base64.b64decode(data, validate=True) if isinstance(data, str) else bytes(data)


def _number(value) -> float:
    """A float field; JSON has no NaN, so writers put null for one."""
    return math.nan if value is None else float(value)


def foxglove_image(index: int, recv_ns: int, msgtype: str, msg) -> ImageMsg:
    """An ImageMsg from a Foxglove CompressedVideo / CompressedImage / RawImage."""
    stamp = _stamp_ns(msg.timestamp)
    if msgtype == FOXGLOVE_RAW_TYPE:
        pixels = RawPixels(
            str(msg.encoding),
            int(msg.width),
            int(msg.height),
            int(msg.step),
            np.frombuffer(_payload(msg.data), np.uint8),
        )
        return ImageMsg(index, stamp, recv_ns, "raw", pixels.encoding, pixels)
    data = _payload(msg.data)
    if msgtype == FOXGLOVE_VIDEO_TYPE:
        return ImageMsg(index, stamp, recv_ns, "video", str(msg.format).lower(), data)
    return ImageMsg(index, stamp, recv_ns, "compressed", still_encoding(data), data)


def foxglove_poses(msgtype: str, msg, recv_ns: int, tf_frames: tuple[str, str] | None) -> list[PoseMsg]:
    """Pose records of a PoseInFrame (one) or a FrameTransform(s) (one per transform of the pair)."""
    if msgtype == FOXGLOVE_POSE_TYPE:
        p = msg.pose
        return [
            PoseMsg(_stamp_ns(msg.timestamp), recv_ns, float(p.position.x), float(p.position.y), yaw_of(p.orientation))
        ]
    if tf_frames is None:
        raise ValueError("a tf odometry topic needs the dataset's tf_frames (parent, child)")
    parent, child = (f.lstrip("/") for f in tf_frames)
    transforms = msg.transforms if msgtype == FOXGLOVE_TFS_TYPE else [msg]
    return [
        PoseMsg(_stamp_ns(t.timestamp), recv_ns, float(t.translation.x), float(t.translation.y), yaw_of(t.rotation))
        for t in transforms
        if t.parent_frame_id.lstrip("/") == parent and t.child_frame_id.lstrip("/") == child
    ]


def foxglove_fix(msg, recv_ns: int) -> GpsMsg:
    """A LocationFix: a fix (status 0) unless latitude or longitude is NaN (-1)."""
    lat, lon = _number(msg.latitude), _number(msg.longitude)
    return GpsMsg(_stamp_ns(msg.timestamp), recv_ns, lat, lon, -1 if math.isnan(lat) or math.isnan(lon) else 0)


def _records(role: str, msgtype: str, msg, recv_ns: int, index: int, tf_frames: tuple[str, str] | None) -> list[Record]:
    """The records of one decoded message: Foxglove schemas here, ROS 2 types by the shared table."""
    if not msgtype.startswith("foxglove."):
        return ros_records(role, msgtype, msg, recv_ns, index, tf_frames)
    if role == "image":
        return [foxglove_image(index, recv_ns, msgtype, msg)]
    if role == "odom":
        return foxglove_poses(msgtype, msg, recv_ns, tf_frames)
    return [foxglove_fix(msg, recv_ns)]


class McapLog(LogReader):
    """One bare MCAP file (see the module docstring). Opening reads the summary (or, without one,
    scans the file once); raises LogError('unreadable') naming the file when it is not MCAP."""

    def __init__(self, path: Path, source: str):
        self.path, self.source = Path(path), source
        try:
            self._file: IO[bytes] | None = self.path.open("rb")
            self._listing = _listing(self._file)
        except CONTAINER_ERRORS as exc:
            self.close()
            raise LogError(
                "unreadable", f"{source}: cannot open {self.path.name}: {type(exc).__name__}: {exc}"
            ) from exc
        self._types = {
            cid: _type_name(c, self._listing.schemas.get(c.schema_id)) for cid, c in self._listing.channels.items()
        }
        self.topics = {}
        for cid, channel in sorted(self._listing.channels.items()):
            self.topics.setdefault(channel.topic, self._types[cid])

    @property
    def all_ros2(self) -> bool:
        """The file has channels and all are ROS 2 CDR (what :class:`~fleetdata.pipeline.logs.rosbags_log.RosbagsLog`
        reads)."""
        channels = self._listing.channels.values()
        return bool(channels) and all(_is_ros2(c, self._listing.schemas.get(c.schema_id)) for c in channels)

    def _messages(self, topics: set[str]) -> Iterator[tuple[Channel, Message]]:
        summary = self._listing.summary
        if summary is None or not summary.chunk_indexes:
            return _linear(self._file, topics)
        return _indexed(self._file, summary, {cid for cid, c in summary.channels.items() if c.topic in topics})

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        role_of = {topic: role for role, topic in roles.items()}
        counts = dict.fromkeys(role_of, 0)
        decoders = _Decoders(self._listing.schemas)
        messages = self._messages(set(role_of))
        last_recv = None
        while True:
            try:
                channel, message = next(messages)
            except StopIteration:
                return
            except CONTAINER_ERRORS as exc:
                where = "before the first message" if last_recv is None else f"after receive time {last_recv}"
                why = "the file ends mid-record" if isinstance(exc, EndOfFile) else f"{type(exc).__name__}: {exc}"
                raise LogBroken(f"{self.source}: the log cannot be read {where}: {why}", last_recv) from exc
            last_recv = message.log_time
            yield from self._convert(role_of[channel.topic], channel, message, counts, decoders, want_image, tf_frames)

    def _convert(
        self,
        role: str,
        channel: Channel,
        message: Message,
        counts: dict[str, int],
        decoders: _Decoders,
        want_image: Callable[[int], bool] | None,
        tf_frames: tuple[str, str] | None,
    ) -> Iterator[tuple[str, Record]]:
        """The records of one message (a BadMsg when it does not decode); counts it on its topic."""
        index = counts[channel.topic]
        counts[channel.topic] += 1
        msgtype, recv_ns = self._types.get(channel.id, ""), message.log_time
        yield from message_records(
            role,
            channel.topic,
            KIND.get(msgtype, "raw"),
            index,
            recv_ns,
            lambda: _records(role, msgtype, decoders.decode(channel, message.data), recv_ns, index, tf_frames),
            MESSAGE_ERRORS,
            want_image,
        )

    def close(self) -> None:
        if getattr(self, "_file", None) is not None:
            self._file.close()
            self._file = None
