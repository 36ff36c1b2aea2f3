"""H.264 / H.265 access units in, pictures out: one libavcodec decoder per stream.

Input: one access unit per :meth:`VideoDecoder.send` (Annex B), in decode (file) order, each with
its message index and stamp (the presentation time of the picture it holds). Output, one result
per index sent or skipped, in increasing index order: :class:`~fleetdata.pipeline.video.pictures.Decoded`
(``yuv420`` planes, views into the decoder's frame, no copy) or
:class:`~fleetdata.pipeline.video.pictures.Failure`.

Streams may reorder (B-frames, B-pyramids, open GOPs): libavcodec returns pictures in
presentation order, each carrying the pts of its packet, which is its message index; the decoder
holds finished pictures until every lower index has its result.

Damage costs the frames up to the next keyframe, never more: an empty access unit is a gap, not
sent (an empty packet is libavcodec's end-of-stream signal, after which a decoder takes nothing
more); a decoder that raises anything but a plain decoding error is replaced by a fresh one, which
starts again at the next keyframe; a sequence parameter set declaring more than ``max_pixels``
pixels is refused by libavcodec itself (its ``max_pixels`` option) before it allocates a picture,
so that keyframe's pictures are lost, and a picture larger than that which still came out would be
a corrupt_frame (:func:`fleetdata.pipeline.video.pictures.oversized`).
"""

from __future__ import annotations

from collections import deque
from typing import TypeGuard

import av
import numpy as np

from fleetdata.pipeline.logs.messages import VideoCodec
from fleetdata.pipeline.video.pictures import MAX_PIXELS, Decoded, Failure, oversized
from fleetdata.pipeline.video.undistort import yuv_to_bgr_matrix

# x264 and x265 allow at most 16 consecutive B-frames, and the B-frames an anchor picture precedes
# in presentation come right after it in decode order: a reordering decoder returns a picture
# before any picture sent more than 16 packets after it.
MAX_B_FRAMES = 16
NO_KEYFRAME = ("no_keyframe_yet", "before the stream's first keyframe")
FIRST_LEADING = (
    "no_keyframe_yet",
    "leading picture of the stream's first keyframe (references frames from before the stream starts)",
)

Taint = tuple[str, str]  # (reason, cause) shared by the frames from here to the next keyframe
# NAL unit types of a keyframe (an IDR picture in H.264; IRAP, 16-23, in H.265), by decoder name:
# (shift, mask, types) of the header byte after the start code.
_KEY_NALS = {"h264": (0, 0x1F, range(5, 6)), "hevc": (1, 0x3F, range(16, 24))}


def holds_keyframe(codec: str, data: bytes) -> bool:
    """Whether an Annex B access unit holds a keyframe NAL unit (read from the NAL headers only)."""
    shift, mask, types = _KEY_NALS[codec]
    at = data.find(b"\x00\x00\x01")
    while 0 <= at < len(data) - 3:
        if ((data[at + 3] >> shift) & mask) in types:
            return True
        at = data.find(b"\x00\x00\x01", at + 3)
    return False


def _unkeyed(taint: Taint | None) -> TypeGuard[Taint]:
    """Whether a taint says the stream has not reached its first keyframe (expected, not damage)."""
    return taint is not None and taint[0] == NO_KEYFRAME[0]


def plane_view(plane) -> np.ndarray:
    """A frame plane as an (h, w) uint8 array without copying (rows are line_size bytes apart)."""
    return np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[:, : plane.width]


def open_decoder(codec: VideoCodec, max_pixels: int = MAX_PIXELS) -> av.VideoCodecContext:
    """A single-threaded libavcodec decoder: the only setting whose damage detection is deterministic.

    Measured on a damaged H.264 stream: with frame threads FFmpeg reports a damaged packet's error
    packets late and, by thread timing, sometimes passes its concealed picture as good (1 of 15
    runs of a truncated packet); with slice threads a garbled packet's picture is not flagged at
    all. Single-threaded, both are caught every time. The build runs one single-threaded worker per
    core, so decoder threads would only oversubscribe the cores anyway.

    ``max_pixels``: libavcodec refuses a stream whose parameter sets declare larger pictures
    (av_image_check_size2) before allocating any."""
    ctx = av.CodecContext.create(codec, "r")
    ctx.thread_type = "NONE"
    ctx.thread_count = 1
    ctx.options = {"max_pixels": str(int(max_pixels))}
    return ctx


class VideoDecoder:
    """One H.264/H.265 stream: packets in, Decoded / Failure out in increasing index order (see the
    module docstring).

    Verdicts follow decode (index) order: frames before the first keyframe are ``no_keyframe_yet``;
    a damaged or missing picture is ``corrupt_frame`` and taints every later index up to the next
    keyframe. A keyframe's leading pictures (decoded after it, presented before it: stamp earlier)
    may reference what preceded it, so they share the verdict of the frames before that keyframe;
    nothing references them, so losing one taints nothing else. A picture counts as missing only
    once it can no longer come: a later index came out of a decoder that does not reorder, or one
    more than ``MAX_B_FRAMES`` later out of one that does, or the stream ended. Finished pictures
    wait at most that long for a missing lower index."""

    def __init__(self, codec: VideoCodec, max_pixels: int = MAX_PIXELS):
        self.codec, self.max_pixels = codec, max_pixels
        self.ctx = open_decoder(codec, max_pixels)
        self._pending: deque[int] = deque()  # indices sent or skipped, not yet emitted (increasing)
        self._stamps: dict[int, int] = {}
        self._skipped: dict[int, str] = {}  # index -> why it never reached the decoder
        self._keys_sent: set[int] = set()  # indices holding a keyframe sent before the first one decoded
        self._ready: dict[int, av.VideoFrame] = {}  # pictures out of the decoder, waiting for earlier indices
        self._newest = -1  # highest index the decoder has returned a picture for
        self._taint: Taint | None = NO_KEYFRAME  # why the frames from here to the next keyframe are unusable
        self._key: tuple[int, Taint | None] | None = None  # latest keyframe's stamp and the taint before it
        self._matrices: dict[tuple[int, int], np.ndarray] = {}

    def send(self, index: int, stamp_ns: int, data: bytes) -> list[Decoded | Failure]:
        """Decode one access unit; returns the results that became final (maybe none, maybe several)."""
        if not len(data):  # av.Packet(b"") would be the end-of-stream signal: see the module docstring
            return self.skip(index, stamp_ns, f"frame {index}: empty video message (0 bytes)")
        packet = av.Packet(data)
        packet.pts = index
        self._pending.append(index)
        self._stamps[index] = stamp_ns
        if _unkeyed(self._taint) and holds_keyframe(self.codec, data):
            self._keys_sent.add(index)  # if its picture is lost: damage, not a stream starting mid-GOP
        try:
            frames = self.ctx.decode(packet)
        except av.FFmpegError as exc:
            frames = []  # the damaged picture then never comes out, or comes out flagged corrupt
            if isinstance(exc, av.EOFError):
                self._reopen()
        except Exception:  # noqa: BLE001 - anything else leaves the decoder in an unknown state
            frames = []
            self._reopen()
        return self._collect(frames, final=False)

    def _reopen(self) -> None:
        """A fresh decoder for the rest of the stream (the old one takes no more packets): the
        pictures still inside the old one are lost, and decoding resumes at the next keyframe."""
        self.ctx = open_decoder(self.codec, self.max_pixels)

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
        except Exception:  # noqa: BLE001 - what did not come out by now is lost, whatever the error
            frames = []
        return self._collect(frames, final=True)

    def _collect(self, frames, final: bool) -> list[Decoded | Failure]:
        for frame in frames:
            if frame.pts in self._stamps:  # else its index was already given up as lost
                self._ready[frame.pts] = frame
                self._newest = max(self._newest, int(frame.pts))
        # ctx.has_b_frames is a bool in PyAV; reorder_depth is libavcodec's count, read after each
        # packet because the decoder raises it when a stream turns out to reorder more.
        horizon = self._newest - (MAX_B_FRAMES if self.ctx.reorder_depth else 0)
        out: list[Decoded | Failure] = []
        while self._pending:
            index = self._pending[0]
            if index in self._ready:
                out.append(self._judge(index, self._ready.pop(index)))
            elif index in self._skipped or final or index < horizon:
                out.append(self._lost(index, self._skipped.pop(index, None)))
            else:
                break  # its picture may still come
            self._pending.popleft()
            del self._stamps[index]
            self._keys_sent.discard(index)
        return out

    def _before(self, index: int) -> tuple[bool, Taint | None]:
        """Whether ``index`` (decoded after the latest keyframe) is one of its leading pictures, and the
        taint it inherits: for a leading picture, the one in force before that keyframe."""
        if self._key is None or self._stamps[index] >= self._key[0]:
            return False, self._taint
        return True, FIRST_LEADING if self._key[1] == NO_KEYFRAME else self._key[1]

    def _lost(self, index: int, cause: str | None) -> Failure:
        stamp = self._stamps[index]
        leading, before = self._before(index)
        if index in self._keys_sent:  # a keyframe that gave no picture (damaged, or its size refused)
            before = None
        if _unkeyed(before):
            return Failure(index, stamp, *before)
        if not leading:
            self._taint = (
                "corrupt_frame",
                f"later frames reference frame {index}, which did not decode, up to the next keyframe",
            )
        return Failure(
            index, stamp, "corrupt_frame", cause or f"frame {index}: no picture decoded (corrupt or truncated)"
        )

    def _judge(self, index: int, frame: av.VideoFrame) -> Decoded | Failure:
        stamp = self._stamps[index]
        leading, before = self._before(index)
        if frame.key_frame and not frame.is_corrupt and not leading:
            self._key, self._taint, before = (stamp, self._taint), None, None
        big = oversized(frame.width, frame.height, self.max_pixels)
        if (frame.is_corrupt or big) and not _unkeyed(before):
            if not leading:
                self._taint = (
                    "corrupt_frame",
                    f"later frames reference frame {index}, which was damaged, up to the next keyframe",
                )
            damage = f"picture {big}" if big else "decoder reported a damaged picture"
            return Failure(index, stamp, "corrupt_frame", f"frame {index}: {damage}")
        if before is not None:
            return Failure(index, stamp, *before)
        try:
            return self._decoded(index, stamp, frame)
        except Exception as exc:  # noqa: BLE001 - a picture that does not convert costs itself
            return Failure(index, stamp, "corrupt_frame", f"frame {index}: picture does not convert ({exc})")

    def _decoded(self, index: int, stamp: int, frame: av.VideoFrame) -> Decoded:
        if frame.format.name not in ("yuv420p", "yuvj420p"):
            frame = frame.reformat(format="yuv420p")
        full = frame.format.name == "yuvj420p" or int(frame.color_range) == 2
        key = (int(frame.colorspace), 2 if full else 1)
        if key not in self._matrices:
            self._matrices[key] = yuv_to_bgr_matrix(*key)
        return Decoded(
            index,
            stamp,
            "yuv420",
            (frame.width, frame.height),
            tuple(plane_view(p) for p in frame.planes[:3]),
            self._matrices[key],
            full,
        )
