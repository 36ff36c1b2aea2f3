"""H.264 / H.265 access units in, pictures out: one libavcodec decoder per stream.

Input: one access unit per :meth:`VideoDecoder.send` (Annex B), in decode (file) order, each with
its message index and stamp. Output: :class:`~pipeline.video.pictures.Decoded` (``yuv420`` planes,
views into the decoder's frame, no copy) or :class:`~pipeline.video.pictures.Failure`, in
increasing index order.
"""

from __future__ import annotations

from collections import deque

import av
import numpy as np

from pipeline.video.pictures import Decoded, Failure
from pipeline.video.undistort import yuv_to_bgr_matrix

VIDEO_CODECS = {"h264": "h264", "avc": "h264", "h265": "hevc", "hevc": "hevc"}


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
