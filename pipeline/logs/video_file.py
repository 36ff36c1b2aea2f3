"""H.264 / H.265 access units of a video file (MP4, MPEG-TS, an HLS playlist's segments), for release readers.

Input: a video file FFmpeg's demuxers read (``.mp4`` / ``.mov`` with ``avcC`` / ``hvcC`` extradata,
``.ts`` with Annex B in-band parameter sets). Output: :class:`VideoPacket` per access unit of the
first video stream, in file (decode) order: the bytes in Annex B (what the video stage's decoder
takes, :mod:`fleetdata.pipeline.video.codec`), converted from MP4's length-prefixed form by FFmpeg's
``h264_mp4toannexb`` / ``hevc_mp4toannexb`` bitstream filter, which also puts the parameter sets
in front of every keyframe; ``pts_ns``: its presentation time in ns on the file's own clock
(``None`` when the container gives none); ``keyframe`` as the demuxer flags it.

A file that cannot be opened, has no video stream or has a codec other than H.264 / H.265 raises
:class:`~fleetdata.pipeline.logs.errors.LogError` (``unreadable`` / ``unsupported_encoding``); a file
that breaks off part-way (truncated, damaged box or TS packets) yields what came before and then
raises :class:`~fleetdata.pipeline.logs.errors.LogBroken` naming the file.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
from av.bitstream import BitStreamFilterContext

from fleetdata.pipeline.logs.errors import LogBroken, LogError

# Decoder name (as VIDEO_FORMATS and ImageMsg.encoding spell it) and the filter that turns the
# codec's MP4 form into Annex B.
_CODECS = {"h264": ("h264", "h264_mp4toannexb"), "hevc": ("h265", "hevc_mp4toannexb")}


@dataclass(frozen=True)
class VideoPacket:
    data: bytes  # one access unit, Annex B
    pts_ns: int | None
    keyframe: bool


def _length_prefixed(extradata: bytes | None) -> bool:
    """Whether the stream's extradata is an avcC / hvcC record (MP4 form), not Annex B start codes."""
    if not extradata:
        return False
    return not extradata.startswith((b"\x00\x00\x01", b"\x00\x00\x00\x01"))


def video_encoding(path: Path, source: str) -> str:
    """'h264' or 'h265': the codec of the file's first video stream (LogError as for reading)."""
    with _open(path, source) as container:
        return _CODECS[_stream(container, path, source).codec_context.name][0]


def _open(path: Path, source: str) -> av.container.InputContainer:
    try:
        return av.open(str(path), "r")
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise LogError("unreadable", f"{source}: cannot open video {path.name}: {exc}") from exc


def _stream(container, path: Path, source: str):
    if not container.streams.video:
        raise LogError("unreadable", f"{source}: {path.name} has no video stream")
    stream = container.streams.video[0]
    if stream.codec_context.name not in _CODECS:
        raise LogError(
            "unsupported_encoding",
            f"{source}: {path.name} is {stream.codec_context.name}, not H.264 / H.265",
        )
    return stream


def video_packets(path: Path, source: str) -> Iterator[VideoPacket]:
    """The access units of ``path`` (see the module docstring)."""
    with _open(path, source) as container:
        stream = _stream(container, path, source)
        bsf = (
            BitStreamFilterContext(_CODECS[stream.codec_context.name][1], stream)
            if _length_prefixed(stream.codec_context.extradata)
            else None
        )
        time_base = stream.time_base
        count = 0
        try:
            for packet in container.demux(stream):
                if packet.size == 0:
                    continue  # the demuxer's end-of-stream flush packet
                for out in bsf.filter(packet) if bsf is not None else (packet,):
                    pts = out.pts if out.pts is not None else out.dts
                    pts_ns = None if pts is None else int(round(pts * time_base * 1_000_000_000))
                    yield VideoPacket(bytes(out), pts_ns, bool(out.is_keyframe))
                    count += 1
        except (av.FFmpegError, OSError, ValueError) as exc:
            raise LogBroken(f"{source}: video {path.name} breaks off after {count} packet(s): {exc}") from exc
