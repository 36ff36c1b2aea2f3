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

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from struct import error as struct_error

import av
import cv2
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.highlevel.anyreader import AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from tqdm import tqdm

from pipeline.video.undistort import yuv_to_bgr_matrix

VIDEO_TYPE = "foxglove_msgs/msg/CompressedVideo"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
RAW_TYPE = "sensor_msgs/msg/Image"
IMAGE_TYPES = (VIDEO_TYPE, COMPRESSED_TYPE, RAW_TYPE)
VIDEO_CODECS = {"h264": "h264", "avc": "h264", "h265": "hevc", "hevc": "hevc"}
RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
# What rosbags raises for a damaged file or message (as the ingest stage treats them).
READ_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, OSError, ValueError, KeyError,
               AssertionError, EOFError, IndexError, struct_error)
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


@dataclass(frozen=True, eq=False)
class Decoded:
    """Pixels of one message. ``planes``: yuv420 -> (Y, U, V); bgr / rgb / gray -> (image,)."""

    index: int
    stamp_ns: int
    layout: str  # yuv420 | bgr | rgb | gray
    size: tuple[int, int]  # (w, h) of the full-resolution image
    planes: tuple[np.ndarray, ...]
    bgr_matrix: np.ndarray | None = None  # yuv420: (3, 4) colour transform for cv2.transform
    full_range: bool = False  # yuv420: full-range (JPEG) levels


@dataclass(frozen=True)
class Failure:
    """A message that gives no usable image; ``cause`` says why (shared by the frames of one span)."""

    index: int
    stamp_ns: int | None  # None where the message was never read
    reason: str  # a schemas.tables.QUARANTINE_REASONS code
    cause: str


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


def plane_view(plane) -> np.ndarray:
    """A frame plane as an (h, w) uint8 array without copying (rows are line_size bytes apart)."""
    return np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[:, :plane.width]


def open_decoder(codec: str, threads: int = 0) -> av.VideoCodecContext:
    """A libavcodec decoder with frame + slice threads (``threads`` 0: FFmpeg picks, one per core)."""
    ctx = av.CodecContext.create(codec, "r")
    ctx.thread_type = "AUTO"
    ctx.thread_count = threads
    return ctx


class VideoDecoder:
    """One H.264/H.265 stream: packets in, Decoded / Failure out in increasing index order (see the
    module docstring). Pictures are judged in decode order, so damage taints the frames after it."""

    def __init__(self, codec: str, threads: int = 0):
        self.ctx = open_decoder(codec, threads)
        self._pending: deque[int] = deque()  # indices sent or skipped, not yet emitted (increasing)
        self._stamps: dict[int, int] = {}
        self._skipped: dict[int, str] = {}  # index -> why it never reached the decoder
        self._ready: dict[int, av.VideoFrame] = {}  # pictures out of the decoder, waiting for earlier indices
        self._newest = -1  # highest index the decoder has returned a picture for
        self._seen_keyframe = False
        self._taint: str | None = None  # why the frames from here to the next keyframe are unusable
        self._matrices: dict[tuple[int, int], np.ndarray] = {}

    def send(self, index: int, stamp_ns: int, data: bytes) -> list[Decoded | Failure]:
        """Decode one access unit; returns the results that became final (maybe none, maybe several)."""
        packet = av.Packet(data)
        packet.pts = index
        self._pending.append(index)
        self._stamps[index] = stamp_ns
        try:
            frames = self.ctx.decode(packet)
        except av.FFmpegError:
            frames = []  # the damaged picture then never comes out, or comes out flagged corrupt
        return self._collect(frames, final=False)

    def skip(self, index: int, stamp_ns: int, cause: str) -> list[Decoded | Failure]:
        """A packet that cannot be sent (unreadable message): a gap in the stream, like a lost picture."""
        self._pending.append(index)
        self._stamps[index] = stamp_ns
        self._skipped[index] = cause
        return self._collect([], final=False)

    def flush(self) -> list[Decoded | Failure]:
        """End of stream: drain the decoder; every index sent gets its result."""
        try:
            frames = self.ctx.decode(None)
        except av.FFmpegError:
            frames = []
        return self._collect(frames, final=True)

    def _collect(self, frames, final: bool) -> list[Decoded | Failure]:
        for frame in frames:
            if frame.pts in self._stamps:
                self._ready[frame.pts] = frame
                self._newest = max(self._newest, int(frame.pts))
        out: list[Decoded | Failure] = []
        window = self.ctx.has_b_frames  # how far the decoder may reorder pictures
        while self._pending:
            index = self._pending[0]
            if index in self._ready:
                out.append(self._judge(self._ready.pop(index), self._stamps[index]))
            elif index in self._skipped or final or index < self._newest - window:
                out.append(self._lost(index, self._stamps[index], self._skipped.pop(index, None)))
            else:
                break  # its picture may still come
            self._pending.popleft()
            del self._stamps[index]
        return out

    def _lost(self, index: int, stamp_ns: int, cause: str | None) -> Failure:
        if not self._seen_keyframe:
            return Failure(index, stamp_ns, "corrupt_frame", "before the stream's first keyframe")
        self._taint = f"later frames reference frame {index}, which did not decode, up to the next keyframe"
        return Failure(index, stamp_ns, "corrupt_frame", cause or f"frame {index}: no picture decoded (corrupt or truncated)")

    def _judge(self, frame: av.VideoFrame, stamp_ns: int) -> Decoded | Failure:
        index = int(frame.pts)
        if frame.key_frame and not frame.is_corrupt:
            self._seen_keyframe, self._taint = True, None
        if frame.is_corrupt and self._seen_keyframe:
            self._taint = f"later frames reference frame {index}, which was damaged, up to the next keyframe"
            return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: decoder reported a damaged picture")
        if not self._seen_keyframe:
            return Failure(index, stamp_ns, "corrupt_frame", "before the stream's first keyframe")
        if self._taint is not None:
            return Failure(index, stamp_ns, "corrupt_frame", self._taint)
        if frame.format.name not in ("yuv420p", "yuvj420p"):
            frame = frame.reformat(format="yuv420p")
        full = frame.format.name == "yuvj420p" or int(frame.color_range) == 2
        key = (int(frame.colorspace), 2 if full else 1)
        if key not in self._matrices:
            self._matrices[key] = yuv_to_bgr_matrix(*key)
        return Decoded(index, stamp_ns, "yuv420", (frame.width, frame.height),
                       tuple(plane_view(p) for p in frame.planes[:3]), self._matrices[key], full)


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


def decode_raw(index: int, stamp_ns: int, msg) -> Decoded | Failure:
    """A sensor_msgs/Image (rgb8, bgr8, mono8; ``step`` bytes per row) -> Decoded view, or a Failure."""
    encoding = str(msg.encoding).lower()
    channels = RAW_CHANNELS.get(encoding)
    if channels is None:
        return Failure(index, stamp_ns, "wrong_schema",
                       f"raw image encoding {msg.encoding!r} is not supported (supported: {sorted(RAW_CHANNELS)})")
    w, h, step = int(msg.width), int(msg.height), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    row = w * channels
    if w <= 0 or h <= 0 or step < row or data.size < step * (h - 1) + row:
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: {encoding} {w}x{h} step {step} needs "
                       f"{step * (h - 1) + row} bytes, message has {data.size}")
    if data.size < step * h:  # last row's padding omitted
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[:step * h].reshape(h, step)[:, :row]
    layout = {"rgb8": "rgb", "bgr8": "bgr", "mono8": "gray"}[encoding]
    image = rows if channels == 1 else rows.reshape(h, w, channels)
    return Decoded(index, stamp_ns, layout, (w, h), (image,))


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
