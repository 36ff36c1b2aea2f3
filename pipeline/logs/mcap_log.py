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

Reading is in file order, one chunk in memory at a time, by
:class:`~fleetdata.pipeline.logs.mcap_records.McapFile`: with a usable summary, the chunk index in
offset order, skipping chunks that hold none of the wanted channels; without one (a truncated
file, a garbled summary, a writer that wrote none), one pass over the records from the start.
Chunk CRCs are checked: a damaged chunk costs only itself (one
:class:`~fleetdata.pipeline.logs.errors.LogDamage` in :meth:`McapLog.damage`, naming the byte offset
and the messages it held) and reading resumes at the next good chunk.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogDamage, LogError
from fleetdata.pipeline.logs.mcap_records import Lost, McapFile, file_damage, lost_damage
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
from fleetdata.pipeline.logs.reader import LogReader, message_records, nonempty

# (message encoding, schema encoding) pairs this reader decodes; ROS 2 ones rosbags reads as well.
DECODED = {("json", "jsonschema"), ("protobuf", "protobuf"), ("cdr", "ros2msg")}
ROS2_SCHEMAS = {"ros2msg", "ros2idl"}
# What the mcap library and its decompressors raise for damaged bytes (lz4 raises RuntimeError).
CONTAINER_ERRORS = READ_ERRORS + (McapError, zstandard.ZstdError, RuntimeError)
# A message whose bytes or fields do not fit its schema fails on decoding or conversion.
MESSAGE_ERRORS = CONTAINER_ERRORS + (DecodeError, AttributeError, TypeError)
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


def _records(
    role: str, msgtype: str, msg, recv_ns: int, index: int, tf_frames: tuple[str, str] | None
) -> Sequence[Record]:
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
            self._mcap = McapFile(self.path)
        except CONTAINER_ERRORS as exc:
            raise LogError(
                "unreadable", f"{source}: cannot open {self.path.name}: {type(exc).__name__}: {exc}"
            ) from exc
        self._channels, self._schemas = self._mcap.channels, self._mcap.schemas
        self._damage = file_damage(source, self._mcap, False)
        self._types = {cid: _type_name(c, self._schemas.get(c.schema_id)) for cid, c in self._channels.items()}
        self.topics = {}
        for cid, channel in sorted(self._channels.items()):
            self.topics.setdefault(channel.topic, self._types[cid])

    @property
    def all_ros2(self) -> bool:
        """The file has channels and all are ROS 2 CDR (what
        :class:`~fleetdata.pipeline.logs.ros2_mcap.Ros2McapLog` reads)."""
        channels = self._channels.values()
        return bool(channels) and all(_is_ros2(c, self._schemas.get(c.schema_id)) for c in channels)

    def damage(self) -> list[LogDamage]:
        return list(self._damage)

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        role_of = {topic: role for role, topic in roles.items()}
        counts = dict.fromkeys(role_of, 0)
        decoders = _Decoders(self._schemas)
        wanted = {cid for cid, c in self._channels.items() if c.topic in role_of}
        lost: list[Lost] = []
        self._damage = []
        for item in self._mcap.items(wanted):
            if isinstance(item, Lost):
                lost.append(item)
                continue
            channel = self._channels[item.channel_id]
            yield from self._convert(role_of[channel.topic], channel, item, counts, decoders, want_image, tf_frames)
        cut = any(x.end == self._mcap.size for x in lost)
        self._damage = file_damage(self.source, self._mcap, cut) + [
            lost_damage(self.source, self._mcap, x, wanted) for x in lost
        ]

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
            lambda: _records(
                role, msgtype, decoders.decode(channel, nonempty(message.data)), recv_ns, index, tf_frames
            ),
            MESSAGE_ERRORS,
            want_image,
        )

    def close(self) -> None:
        self._mcap.close()  # idempotent
