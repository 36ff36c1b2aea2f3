"""Write a synthetic log in its source's real on-disk format.

- ROS1 bags (SCAND / SACSoN layouts) with ``rosbags.rosbag1.Writer``: JPEG
  ``sensor_msgs/CompressedImage`` and ``nav_msgs/Odometry``.
- Fleet segments as rosbag2 directories with MCAP storage (CDR), via ``rosbags.rosbag2.Writer``:
  H.264 ``foxglove_msgs/CompressedVideo`` (Annex B, one access unit per message; no B-frames, like
  a robot's encoder, or ``bframes`` B-frames in a B-pyramid with open GOPs, like a phone or action
  camera), ``nav_msgs/Odometry``, ``sensor_msgs/NavSatFix``, ``fleet_msgs/ControlMode``,
  ``nav_msgs/Path``; every chunk's CRC is filled in (:func:`write_chunk_crcs`), so readers check it.

Messages are written in receive-time order (the bag record time); header stamps carry the true
capture times. With B-frames, video messages come in decode order, so their stamps (each the
capture time of the picture it holds) are not monotone. Every file is written under a temporary
name and renamed when complete.
"""

from __future__ import annotations

import heapq
import os
import shutil
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Chunk
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from fleetdata.pipeline.sample_data import messages as m
from fleetdata.pipeline.sample_data.logs import LogTruth
from fleetdata.pipeline.sample_data.render import Renderer

H264_GOP = 40  # a keyframe every 2 s at 20 Hz, as the fleet's encoders are set


@dataclass(frozen=True)
class Topics:
    image: str
    odom: str
    gps: str = "/gps/fix"
    control_mode: str = "/control_mode"
    plan: str = "/planner/path"


Event = tuple[int, int, int]  # (receive time ns, topic rank, message index)


def _events(*streams: np.ndarray) -> Iterator[Event]:
    """Merge per-topic receive-time arrays into one receive-ordered stream."""

    def tagged(rank: int, recv: np.ndarray) -> Iterator[Event]:
        return ((int(t), rank, i) for i, t in enumerate(recv))

    return heapq.merge(*(tagged(rank, recv) for rank, recv in enumerate(streams)))


def _render(truth: LogTruth, renderer: Renderer, stamp_ns: int) -> np.ndarray:
    x, y, yaw = truth.poses.at(stamp_ns)
    return renderer.render(float(x), float(y), float(yaw), (stamp_ns - truth.spec.t0_ns) * 1e-9)


def _odom_msg(store, truth: LogTruth, i: int):
    t_ns = int(truth.odom.stamp_ns[i])
    odometry = truth.reported_odometry
    x, y, yaw = odometry.at(t_ns)
    v, w = odometry.velocity_at(t_ns)
    # Odometry reports the wrapped heading, as a quaternion does.
    return m.odometry(store, t_ns, i, x, y, float(np.angle(np.exp(1j * yaw))), v, w)


MCAP_CRC_AT = 1 + 8 + 3 * 8  # a chunk record's opcode and length, then start, end, uncompressed size


def write_chunk_crcs(mcap_path: Path) -> None:
    """Fill in the CRC32 of every chunk's records in a finished MCAP file, in place: rosbags'
    MCAP writer stores 0 ("not computed", so no reader can check a chunk) and has no option to
    compute them. Only those 4-byte fields change; the same file gives the same bytes."""
    with mcap_path.open("r+b") as f:
        summary = SeekingReader(f).get_summary()
        for index in summary.chunk_indexes if summary else ():
            f.seek(index.chunk_start_offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(f))
            records = (
                chunk.data
                if chunk.compression == ""
                else zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
            )  # rosbags writes none or zstd
            f.seek(index.chunk_start_offset + MCAP_CRC_AT)
            f.write(zlib.crc32(records).to_bytes(4, "little"))


def _replace_atomically(tmp: Path, final: Path) -> None:
    if final.is_dir():
        shutil.rmtree(final)
    os.replace(tmp, final)


def write_ros1_bag(
    path: Path,
    truth: LogTruth,
    renderer: Renderer,
    topics: Topics,
    jpeg_quality: int = 90,
    on_frame: Callable[[], None] | None = None,
) -> dict[str, int]:
    """Write a ROS1 bag with JPEG images and odometry; returns message counts per topic."""
    store = m.ros1_typestore()
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    counts = {topics.image: 0, topics.odom: 0}
    with Ros1Writer(tmp) as writer:
        c_img = writer.add_connection(topics.image, m.COMPRESSED_IMAGE, typestore=store)
        c_odom = writer.add_connection(topics.odom, m.ODOMETRY, typestore=store)
        for recv_ns, rank, i in _events(truth.camera.recv_ns, truth.odom.recv_ns):
            if rank == 0:
                stamp = int(truth.camera.stamp_ns[i])
                ok, jpeg = cv2.imencode(
                    ".jpg", _render(truth, renderer, stamp), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
                )
                assert ok
                msg = m.compressed_image(store, stamp, i, "camera", jpeg.tobytes(), "rgb8; jpeg compressed bgr8")
                writer.write(c_img, recv_ns, store.serialize_ros1(msg, m.COMPRESSED_IMAGE))
                counts[topics.image] += 1
                if on_frame:
                    on_frame()
            else:
                writer.write(c_odom, recv_ns, store.serialize_ros1(_odom_msg(store, truth, i), m.ODOMETRY))
                counts[topics.odom] += 1
    _replace_atomically(tmp, path)
    return counts


def h264_encoder(width: int, height: int, rate_hz: int = 20, bframes: int = 0) -> av.VideoCodecContext:
    """libx264 with a fixed GOP and inline SPS/PPS. ``bframes`` 0: like a robot's low-latency
    encoder (no B-frames, one packet per frame at once); else like a phone or action camera:
    always ``bframes`` B-frames between references, in a B-pyramid, open GOPs, and packets that
    come out in decode order after the encoder's lookahead delay."""
    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height = width, height
    ctx.pix_fmt = "yuv420p"
    ctx.time_base = Fraction(1, rate_hz)
    ctx.framerate = Fraction(rate_hz, 1)
    ctx.thread_count = 1  # parallelism comes from one process per log; one thread keeps it simple
    gop = f"keyint={H264_GOP}:min-keyint={H264_GOP}:scenecut=0"
    if bframes:
        ctx.options = {
            "preset": "veryfast",
            "crf": "23",
            "x264-params": f"{gop}:bframes={bframes}:b-adapt=0:b-pyramid=normal:open-gop=1:repeat-headers=1",
        }
    else:
        ctx.options = {
            "preset": "veryfast",
            "tune": "zerolatency",
            "crf": "23",
            "x264-params": f"{gop}:bframes=0:repeat-headers=1",
        }
    return ctx


def _write_video(
    writer: Ros2Writer,
    conn,
    store,
    encoder: av.VideoCodecContext,
    truth: LogTruth,
    renderer: Renderer,
    i: int,
    recv_ns: int,
) -> int:
    """Encode camera frame ``i`` (pts ``i``; the encoder drained after the last frame) and write the
    packets that came out, in decode order, each stamped with its own frame's capture time and
    received at ``recv_ns``; returns how many."""
    image = _render(truth, renderer, int(truth.camera.stamp_ns[i]))
    frame = av.VideoFrame.from_ndarray(image, format="bgr24").reformat(format="yuv420p")
    frame.pts = i
    packets = encoder.encode(frame)
    if i == len(truth.camera.stamp_ns) - 1:
        packets += encoder.encode(None)
    for packet in packets:
        msg = m.compressed_video(store, int(truth.camera.stamp_ns[packet.pts]), "camera_front", bytes(packet))
        writer.write(conn, recv_ns, store.serialize_cdr(msg, m.COMPRESSED_VIDEO))
    return len(packets)


def _fleet_msg(store, truth: LogTruth, rank: int, i: int) -> tuple[object, str]:
    """Message ``i`` of a fleet topic other than the video: rank 1 odometry, 2 GPS, 3 control mode, 4 plan."""
    if rank == 1:
        return _odom_msg(store, truth, i), m.ODOMETRY
    if rank == 2:
        return m.nav_sat_fix(
            store,
            int(truth.gps.stamp_ns[i]),
            i,
            truth.gps_lat_deg[i],
            truth.gps_lon_deg[i],
            truth.gps_status[i],
            truth.spec.gps_sigma_m,
        ), m.NAV_SAT_FIX
    if rank == 3:
        return m.control_mode(store, int(truth.control.stamp_ns[i]), truth.control_mode[i]), m.CONTROL_MODE
    p = truth.plans[i]
    return m.path(store, p.stamp_ns, p.t_ns, p.x_m, p.y_m, p.yaw_rad), m.PATH


def write_fleet_mcap(
    path: Path,
    truth: LogTruth,
    renderer: Renderer,
    topics: Topics,
    on_frame: Callable[[], None] | None = None,
    h264_bframes: int = 0,
) -> dict[str, int]:
    """Write a fleet segment as a rosbag2 directory with one MCAP file; returns counts per topic.

    Video: one message per encoder packet, in decode order, stamped with the capture time of the
    frame it holds and received when the frame whose encoding released it arrived (so never before
    its own frame's receive time); ``h264_bframes`` as in :func:`h264_encoder`."""
    store = m.ros2_typestore()
    staging = path.parent / f".{path.name}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    # rosbags names the .mcap after its directory, so stage under the final name.
    tmp = staging / path.name
    cam = renderer.camera
    encoder = h264_encoder(cam.width, cam.height, int(round(truth.spec.camera.rate_hz)), h264_bframes)
    counts = dict.fromkeys([topics.image, topics.odom, topics.gps, topics.control_mode, topics.plan], 0)
    plan_recv = np.maximum.accumulate(np.array([p.stamp_ns + 15_000_000 for p in truth.plans], dtype=np.int64))
    writer = Ros2Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_custom_data("robot_instance", truth.spec.robot_instance)
    with writer:
        conns = [
            writer.add_connection(topics.image, m.COMPRESSED_VIDEO, typestore=store),
            writer.add_connection(topics.odom, m.ODOMETRY, typestore=store),
            writer.add_connection(topics.gps, m.NAV_SAT_FIX, typestore=store),
            writer.add_connection(topics.control_mode, m.CONTROL_MODE, typestore=store),
            writer.add_connection(topics.plan, m.PATH, typestore=store),
        ]
        streams = (truth.camera.recv_ns, truth.odom.recv_ns, truth.gps.recv_ns, truth.control.recv_ns, plan_recv)
        for recv_ns, rank, i in _events(*streams):
            if rank == 0:
                counts[topics.image] += _write_video(writer, conns[0], store, encoder, truth, renderer, i, recv_ns)
                if on_frame:
                    on_frame()
            else:
                msg, msgtype = _fleet_msg(store, truth, rank, i)
                writer.write(conns[rank], recv_ns, store.serialize_cdr(msg, msgtype))
                counts[conns[rank].topic] += 1
    write_chunk_crcs(tmp / f"{tmp.name}.mcap")
    _replace_atomically(tmp, path)
    staging.rmdir()
    return counts
