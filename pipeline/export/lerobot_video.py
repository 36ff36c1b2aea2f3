"""The LeRobot export's MP4 files: RGB frames in, one H.264 stream per file out, same bytes every run.

A file holds the frames of several episodes back to back (LeRobot v3 concatenates episodes per
file); frame ``i`` of the file has the presentation time ``i / fps`` s, and each episode starts on
a keyframe, so an episode's frames decode without its predecessor's. The encoder settings are
fixed (:data:`SETTINGS`) and single-threaded, and the container is written bit-exact, so the same
frames give the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np


@dataclass(frozen=True)
class VideoSettings:
    """H.264 encoding of the export: what ``meta/info.json`` records under the video feature's
    ``info`` as LeRobot records its ``VideoEncoderConfig`` (``video.g``, ``video.crf``,
    ``video.preset``, ``video.extra_options``; the thread count is LeRobot's ``encoder_threads``,
    which it does not record)."""

    codec: str = "libx264"
    pix_fmt: str = "yuv420p"
    crf: int = 20  # about 39 dB PSNR against the build's JPEGs at 352x128
    preset: str = "veryfast"  # 2x the speed of "medium" for 0.5 dB
    gop_frames: int = 20  # a keyframe every second at most (and at each episode start)
    threads: int = 1  # x264's output depends on its thread count: fixed for identical bytes
    # Encoder options beyond LeRobot's fields: no B-frames, so decode order is presentation order and
    # every frame's time is exact.
    extra_options: tuple[tuple[str, int], ...] = (("bf", 0),)


SETTINGS = VideoSettings()


class Mp4Writer:
    """One MP4 file being written: :meth:`start_episode`, :meth:`add` its frames (H x W x 3 uint8
    RGB), repeat, :meth:`close`. ``frames`` counts the frames written so far (the next frame's
    index in the file); ``encoded_bytes`` the compressed bytes muxed so far."""

    def __init__(self, path: Path, fps: int, width_px: int, height_px: int, settings: VideoSettings = SETTINGS):
        self.path = path
        self.frames = 0
        self.encoded_bytes = 0
        self._keyframe_next = False
        # bitexact: no encoder version string in the container, so bytes depend on the frames only
        self._container = av.open(
            str(path), "w", format="mp4", options={"movflags": "+faststart"}, container_options={"fflags": "+bitexact"}
        )
        options = {
            "crf": str(settings.crf),
            "preset": settings.preset,
            "g": str(settings.gop_frames),
            **{key: str(value) for key, value in settings.extra_options},
            "threads": str(settings.threads),
        }
        stream = self._container.add_stream(settings.codec, rate=fps, options=options)
        # a codec named at run time is typed as any kind of stream: settings.codec is a video encoder
        assert isinstance(stream, av.VideoStream)
        self._stream = stream
        self._stream.width = width_px
        self._stream.height = height_px
        self._stream.pix_fmt = settings.pix_fmt
        self._stream.codec_context.time_base = Fraction(1, fps)
        self._pix_fmt = settings.pix_fmt

    def start_episode(self) -> None:
        """The next frame added is an episode's first: it is encoded as a keyframe."""
        self._keyframe_next = True

    def add(self, rgb: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=self._pix_fmt)
        frame.pts = self.frames
        if self._keyframe_next:
            frame.pict_type = av.video.frame.PictureType.I
            self._keyframe_next = False
        self._mux(self._stream.encode(frame))
        self.frames += 1

    def close(self) -> None:
        self._mux(self._stream.encode(None))
        self._container.close()

    def _mux(self, packets: list[av.Packet]) -> None:
        for packet in packets:
            self.encoded_bytes += packet.size
            self._container.mux(packet)
