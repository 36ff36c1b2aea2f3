"""Decode a log's image topic into pixel planes, one result per message, in file order.

Input: an open :class:`~fleetdata.pipeline.logs.reader.LogReader` (any container the log layer reads) and
the image topic. Output: an iterator of :class:`~fleetdata.pipeline.video.pictures.Decoded` or
:class:`~fleetdata.pipeline.video.pictures.Failure` in increasing ``index`` order, where ``index`` is the
message's position on the topic in file order: the same count as TIMELINE.frame_index.

Message kinds (the log layer's image table, :mod:`fleetdata.pipeline.logs.messages`):
- video (``foxglove_msgs/msg/CompressedVideo``, h264 / h265, one access unit per message): one
  :class:`~fleetdata.pipeline.video.codec.VideoDecoder` for the whole stream, ``yuv420`` planes;
- compressed stills (JPEG or PNG, kind read from the bytes; JPEG decoded strictly: a frame libjpeg
  warns about is corrupt): ``bgr``;
- raw ``sensor_msgs/msg/Image``: :func:`fleetdata.pipeline.video.raw_image.decode_raw`.

Only indices in ``wanted`` are decoded for still images; video must decode every packet (each frame
references earlier ones) but only wanted frames need their pixels. A message that does not
deserialise, or a video format no decoder reads, is a Failure for its index (for video, a gap that
taints the frames after it up to the next keyframe). Stamps follow the log layer's rule: header
stamp, else the receive time.

Hostile payloads cost one frame: an empty message, a picture declaring more than ``max_pixels``
pixels (:func:`fleetdata.pipeline.video.pictures.oversized`, checked from the header before any
pixel is allocated) and any exception a decoder raises, of whatever type, are a ``corrupt_frame``
Failure for that index (for video: up to the next keyframe, where decoding always resumes).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import av
import cv2
import numpy as np
import simplejpeg
from tqdm import tqdm

from fleetdata.pipeline.logs import LogBroken, LogReader
from fleetdata.pipeline.logs.messages import PNG_MAGIC, VIDEO_FORMATS, BadMsg, ImageMsg, stamp_on
from fleetdata.pipeline.video.codec import VideoDecoder
from fleetdata.pipeline.video.pictures import MAX_PIXELS, Decoded, Failure, oversized
from fleetdata.pipeline.video.raw_image import decode_raw

_PNG_END = b"IEND\xaeB`\x82"
_PNG_IHDR = struct.Struct(">I4sII")  # the first chunk's length, type, width, height


def decode_still(index: int, stamp_ns: int, data: bytes, max_pixels: int = MAX_PIXELS) -> Decoded | Failure:
    """One JPEG or PNG image (kind read from its bytes) -> ``bgr`` Decoded, or a corrupt_frame
    Failure: empty, truncated, oversized (header size checked first) or not decoding cleanly."""
    if not len(data):
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: empty image message (0 bytes)")
    if data[:2] == b"\xff\xd8":
        kind, complete = "JPEG", data.rstrip(b"\x00")[-2:] == b"\xff\xd9"
    elif data[:8] == PNG_MAGIC:
        kind, complete = "PNG", data.rstrip(b"\x00")[-8:] == _PNG_END
    else:
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: neither JPEG nor PNG data")
    if not complete:
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: truncated {kind} (no end marker)")
    image = None
    try:
        problem = _header_problem(kind, data, max_pixels)
        image = None if problem else _pixels(kind, data)
    except Exception as exc:  # noqa: BLE001 - any decoder error is this frame's damage, whatever its type
        problem = f"{kind} does not decode cleanly ({type(exc).__name__}: {exc})"
    if problem is None and image is None:
        problem = f"{kind} does not decode"
    if problem is not None or image is None:  # no image leaves a problem (above)
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: {problem}")
    return Decoded(index, stamp_ns, "bgr", (image.shape[1], image.shape[0]), (image,))


def _header_problem(kind: str, data: bytes, max_pixels: int) -> str | None:
    """Why the size the header declares is refused (see pictures.oversized), read without decoding:
    simplejpeg's header parse for JPEG, the IHDR chunk (always the first, by the PNG spec) for PNG."""
    if kind == "JPEG":
        height, width, _, _ = simplejpeg.decode_jpeg_header(data)
    else:
        length, chunk, width, height = _PNG_IHDR.unpack_from(data, 8) if len(data) >= 24 else (0, b"", 0, 0)
        if chunk != b"IHDR" or length != 13:
            return "PNG does not start with its IHDR chunk"
    problem = oversized(int(width), int(height), max_pixels)
    return None if problem is None else f"{kind} {problem}"


def _pixels(kind: str, data: bytes) -> np.ndarray | None:
    """The image's BGR pixels (None: OpenCV could not decode the PNG). Raises what the decoder raises."""
    if kind == "JPEG":
        # Strict: libjpeg's warnings (corrupt entropy data it papers over) fail the frame; the
        # pixels of a clean JPEG are cv2.imdecode's (both libjpeg-turbo, same IDCT and upsampling).
        return simplejpeg.decode_jpeg(data, colorspace="BGR", strict=True)
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _unusable(
    video: VideoDecoder | None, index: int, stamp_ns: int, reason: str, cause: str
) -> list[Decoded | Failure]:
    """A message that gives no packet or image: through the video decoder once there is one (a gap
    in the stream taints what follows, and results stay in index order), else a Failure now."""
    if video is not None:
        return video.skip(index, stamp_ns, cause)
    return [Failure(index, stamp_ns, reason, cause)]


def iter_frames(
    log: LogReader,
    topic: str,
    wanted: np.ndarray,
    progress: bool = False,
    where: str = "",
    max_pixels: int = MAX_PIXELS,
) -> Iterator[Decoded | Failure]:
    """Decode ``topic`` of an open log (see module docstring), yielding in increasing index order.
    ``wanted``: sorted message indices whose pixels are needed; reading stops after the last of
    them. ``max_pixels``: the largest picture decoded (pictures.MAX_PIXELS). A log that breaks off
    part-way raises LogBroken after everything before it was yielded."""
    if not len(wanted):
        return
    last = int(wanted[-1])
    wanted_set = set(wanted.tolist())
    video: VideoDecoder | None = None
    error: LogBroken | None = None
    bar = tqdm(total=last + 1, unit="frame", desc=f"video {where or topic}", disable=not progress)
    try:
        for _, msg in log.read({"image": topic}, want_image=wanted_set.__contains__):
            assert isinstance(msg, ImageMsg | BadMsg)  # the image role's records
            if msg.index > last:
                break
            bar.update(1)
            if isinstance(msg, BadMsg):
                yield from _unusable(video, msg.index, msg.recv_ns, "corrupt_frame", f"frame {msg.index}: {msg.cause}")
            elif msg.index in wanted_set or msg.kind == "video":
                yield from _decode(msg, video := _video_for(msg, video, max_pixels), max_pixels)
    except LogBroken as exc:
        error = exc
    finally:
        bar.close()
    if video is not None:  # also after a reader failure: the decoder still holds good frames
        yield from video.flush()
    if error is not None:
        raise error


def _decodable(encoding: str) -> bool:
    """A video format with a decoder in this FFmpeg build (an FFmpeg without HEVC exists)."""
    return encoding in VIDEO_FORMATS and VIDEO_FORMATS[encoding] in av.codecs_available


def _video_for(msg: ImageMsg, video: VideoDecoder | None, max_pixels: int) -> VideoDecoder | None:
    """The stream's decoder, made at its first packet in a format a decoder reads."""
    if video is None and msg.kind == "video" and _decodable(msg.encoding):
        return VideoDecoder(VIDEO_FORMATS[msg.encoding], max_pixels)
    return video


def _decode(msg: ImageMsg, video: VideoDecoder | None, max_pixels: int) -> list[Decoded | Failure]:
    stamp = stamp_on("header", msg.header_ns, msg.recv_ns)
    if msg.kind == "compressed":
        return [decode_still(msg.index, stamp, msg.data, max_pixels)]
    if msg.kind == "raw":
        return [decode_raw(msg.index, stamp, msg.data, max_pixels)]
    if video is None or not _decodable(msg.encoding):
        supported = sorted(f for f in VIDEO_FORMATS if _decodable(f))
        return _unusable(
            video,
            msg.index,
            stamp,
            "unsupported_encoding",
            f"video format {msg.encoding!r} is not supported here (supported: {supported})",
        )
    return video.send(msg.index, stamp, msg.data)
