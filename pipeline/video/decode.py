"""Decode a log's image topic into pixel planes, one result per message, in file order.

Input: a ROS1 bag, rosbag2 directory or ``.mcap`` file (read once, streaming, with rosbags'
``AnyReader``) and the image topic. Output: an iterator of :class:`Decoded` or :class:`Failure`
in increasing ``index`` order, where ``index`` is the message's position on the topic in file
order: the same count as TIMELINE.frame_index.

Message types:
- ``foxglove_msgs/msg/CompressedVideo`` (``format`` h264 / h265; one access unit per message, Annex B),
  decoded with PyAV (libavcodec, threads on) in a single decoder for the whole stream. Results are
  ``yuv420`` planes (views into the decoder's frame, no copy).
- ``sensor_msgs/msg/CompressedImage`` with JPEG or PNG data (format read from the bytes): ``bgr``.
- ``sensor_msgs/msg/Image`` raw ``rgb8`` / ``bgr8`` / ``mono8`` (rows ``step`` bytes apart, padding
  allowed): ``rgb`` / ``bgr`` / ``gray`` views into the message buffer.

Only indices in ``wanted`` are decoded for still images; video must decode every packet (each frame
references earlier ones) but only wanted frames need their pixels. A video frame is good only if the
decoder reports no damage and every frame back to its keyframe was good: after a corrupt, truncated
or missing packet, frames until the next keyframe are Failures ("corrupt_frame"), as are frames
before the stream's first keyframe. Pictures are judged and yielded in index (decode) order; one
still missing after the decoder returned a picture ``has_b_frames`` indices later counts as lost
(robot encoders use no B-frames, so that is at once).
Stamps are header stamps in ns (the receive time where a header stamp is zero).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from struct import error as struct_error

import cv2
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.highlevel.anyreader import AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from tqdm import tqdm

from pipeline.video.codec import VIDEO_CODECS, VideoDecoder
from pipeline.video.pictures import Decoded, Failure
from pipeline.video.raw_image import decode_raw

VIDEO_TYPE = "foxglove_msgs/msg/CompressedVideo"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
RAW_TYPE = "sensor_msgs/msg/Image"
IMAGE_TYPES = (VIDEO_TYPE, COMPRESSED_TYPE, RAW_TYPE)
# What rosbags raises for a damaged file or message (as the ingest stage treats them).
READ_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, OSError, ValueError, KeyError,
               AssertionError, EOFError, IndexError, struct_error)
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


class ReadError(Exception):
    """The log cannot be opened, or has no such topic; ``reason`` is the quarantine code."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


class LogBroken(Exception):
    """The log stops being readable part-way through the topic; ``cause`` says after what and why."""

    def __init__(self, cause: str):
        super().__init__(cause)
        self.cause = cause


def _stamp_ns(msg, recv_ns: int) -> int:
    stamp = msg.timestamp if hasattr(msg, "timestamp") else msg.header.stamp
    t = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return t or int(recv_ns)


def decode_still(index: int, stamp_ns: int, data: bytes) -> Decoded | Failure:
    """One JPEG or PNG image (kind read from its bytes) -> ``bgr`` Decoded, or a Failure."""
    if data[:2] == b"\xff\xd8":
        kind, complete = "JPEG", data.rstrip(b"\x00")[-2:] == b"\xff\xd9"
    elif data[:8] == _PNG_MAGIC:
        kind, complete = "PNG", data.rstrip(b"\x00")[-8:] == _PNG_END
    else:
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: neither JPEG nor PNG data")
    if not complete:
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: truncated {kind} (no end marker)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: {kind} does not decode")
    return Decoded(index, stamp_ns, "bgr", (image.shape[1], image.shape[0]), (image,))


def image_topic(reader: AnyReader, candidates: tuple[str, ...], where: str) -> str:
    """The first candidate topic present in the log with an image message type (ingest's rule)."""
    available = {c.topic: c.msgtype for c in reader.connections}
    present = [t for t in candidates if t in available]
    if not present:
        raise ReadError("missing_topic", f"{where}: none of the image topics {list(candidates)} is in the log "
                        f"(topics present: {sorted(available)})")
    if available[present[0]] not in IMAGE_TYPES:
        raise ReadError("wrong_schema", f"{where}: topic {present[0]} has type {available[present[0]]}, expected one "
                        f"of {list(IMAGE_TYPES)}")
    return present[0]


def _messages(reader: AnyReader, conns: list) -> Iterator[tuple[int, object, int, bytes]]:
    """(index, connection, receive ns, raw bytes) per message; a reader failure becomes LogBroken."""
    messages = reader.messages(connections=conns)
    index = 0
    while True:
        try:
            conn, recv_ns, raw = next(messages)
        except StopIteration:
            return
        except READ_ERRORS as exc:
            raise LogBroken(f"the log cannot be read after message {index - 1} of the image topic: "
                            f"{type(exc).__name__}: {exc}") from exc
        yield index, conn, recv_ns, raw
        index += 1


def _unusable(video: VideoDecoder | None, index: int, stamp_ns: int, reason: str, cause: str
              ) -> list[Decoded | Failure]:
    """A message that gives no packet or image: through the video decoder once there is one (a gap
    in the stream taints what follows, and results stay in index order), else a Failure now."""
    if video is not None:
        return video.skip(index, stamp_ns, cause)
    return [Failure(index, stamp_ns, reason, cause)]


def iter_frames(reader: AnyReader, topic: str, wanted: np.ndarray, progress: bool = False, where: str = ""
                ) -> Iterator[Decoded | Failure]:
    """Decode ``topic`` of an open reader (see module docstring), yielding in increasing index order.
    ``wanted``: sorted message indices whose pixels are needed; reading stops after the last of them. A reader failure part-way raises
    LogBroken after everything before it has been yielded."""
    if not len(wanted):
        return
    conns = [c for c in reader.connections if c.topic == topic]
    last = int(wanted[-1])
    wanted_set = set(wanted.tolist())
    video: VideoDecoder | None = None
    error: LogBroken | None = None
    bar = tqdm(total=last + 1, unit="frame", desc=f"video {where or topic}", disable=not progress)
    try:
        for index, conn, recv_ns, raw in _messages(reader, conns):
            if index > last:
                break
            bar.update(1)
            if conn.msgtype != VIDEO_TYPE and index not in wanted_set:
                continue  # still images are independent: skip the ones no tick shows
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except READ_ERRORS as exc:
                yield from _unusable(video, index, int(recv_ns), "corrupt_frame",
                                     f"frame {index}: message does not deserialise ({type(exc).__name__}: {exc})")
                continue
            stamp = _stamp_ns(msg, recv_ns)
            if conn.msgtype == VIDEO_TYPE:
                codec = VIDEO_CODECS.get(str(msg.format).lower())
                if codec is None:
                    yield from _unusable(video, index, stamp, "wrong_schema", f"video format {msg.format!r} is not "
                                         f"supported (supported: {sorted(VIDEO_CODECS)})")
                    continue
                video = video or VideoDecoder(codec)
                yield from video.send(index, stamp, bytes(msg.data))
            elif conn.msgtype == COMPRESSED_TYPE:
                yield decode_still(index, stamp, bytes(msg.data))
            else:
                yield decode_raw(index, stamp, msg)
    except LogBroken as exc:
        error = exc
    finally:
        bar.close()
    if video is not None:  # also after a reader failure: the decoder still holds good frames
        yield from video.flush()
    if error is not None:
        raise error


def open_reader(log_path: Path, where: str) -> AnyReader:
    """An opened AnyReader for a bag / rosbag2 directory / mcap; ReadError('unreadable') if it cannot be opened."""
    try:
        reader = AnyReader([Path(log_path)])
        reader.open()
    except READ_ERRORS as exc:
        raise ReadError("unreadable", f"{where}: cannot open {log_path}: {type(exc).__name__}: {exc}") from exc
    return reader
