"""Write a synthetic log in its source's real on-disk format.

- ROS1 bags (SCAND / SACSoN layouts) with ``rosbags.rosbag1.Writer``: JPEG
  ``sensor_msgs/CompressedImage`` and ``nav_msgs/Odometry``; for the MuSoHu / GND layouts also
  ``sensor_msgs/NavSatFix``, ``sensor_msgs/CameraInfo`` and a head-worn rig's turning pose
  (:class:`Ros1Extras`).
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
import yaml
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
    return m.odometry(store, t_ns, i, float(x), float(y), float(np.angle(np.exp(1j * yaw))), float(v), float(w))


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


def camera_info_msg(store, t_ns: int, seq: int, frame_id: str, camera) -> object:
    """``sensor_msgs/CameraInfo`` of a distortion-free pinhole (a rectified stream's camera_info:
    ``plumb_bob`` with D = 0, R = I, P = [K | 0])."""
    K = [camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0]
    P = [camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    t = store.types
    return t["sensor_msgs/msg/CameraInfo"](
        header=m.header(store, t_ns, frame_id, seq),
        height=camera.height,
        width=camera.width,
        distortion_model="plumb_bob",
        D=np.zeros(5),
        K=np.array(K, dtype=np.float64),
        R=np.eye(3).ravel(),
        P=np.array(P, dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


CAMERA_INFO = "sensor_msgs/msg/CameraInfo"


def camera_info_yaml(camera, camera_name: str) -> str:
    """The camera_info YAML (camera_calibration_parsers' layout) of a distortion-free pinhole, as
    ``rosrun camera_calibration_parsers convert`` or a camera driver's calibration file holds it."""
    k = [camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0]
    p = [camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    doc = {
        "image_width": int(camera.width),
        "image_height": int(camera.height),
        "camera_name": camera_name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in k]},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in np.eye(3).ravel()]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in p]},
    }
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


@dataclass(frozen=True)
class Ros1Extras:
    """What a ROS1 bag holds beyond SCAND's image and odometry (all off by default):
    ``gps_topic``: the truth's GPS fixes as ``sensor_msgs/NavSatFix``; ``camera_info_topic``: the
    renderer's (pinhole, distortion-free) camera as ``sensor_msgs/CameraInfo``, one per image with
    its stamp; ``sensor_yaw_rad``: yaw (rad) of the sensor rig relative to the body at given stamps
    (a head-worn camera): the odometry's orientation and the rendered view turn by it, its twist is
    the rig's; ``image_frame_id``/``image_format``: the image messages' frame and format strings."""

    gps_topic: str | None = None
    camera_info_topic: str | None = None
    sensor_yaw_rad: Callable[[np.ndarray], np.ndarray] | None = None
    image_frame_id: str = "camera"
    image_format: str = "rgb8; jpeg compressed bgr8"


def _rig_odom_msg(store, truth: LogTruth, i: int, sensor_yaw_rad: Callable[[np.ndarray], np.ndarray]):
    """Odometry of a rig turning by ``sensor_yaw_rad`` on the body: body position, rig orientation,
    the rig's forward speed and yaw rate (numerical derivative of its offset over 1 ms)."""
    t_ns = int(truth.odom.stamp_ns[i])
    x, y, yaw = truth.reported_odometry.at(t_ns)
    v, w = truth.reported_odometry.velocity_at(t_ns)
    off = sensor_yaw_rad(np.array([t_ns - 500_000, t_ns, t_ns + 500_000], dtype=np.int64))
    rig_yaw = float(yaw + off[1])
    return m.odometry(
        store,
        t_ns,
        i,
        float(x),
        float(y),
        float(np.angle(np.exp(1j * rig_yaw))),
        float(v * np.cos(off[1])),
        float(w + (off[2] - off[0]) / 1e-3),
    )


def write_ros1_bag(
    path: Path,
    truth: LogTruth,
    renderer: Renderer,
    topics: Topics,
    jpeg_quality: int = 90,
    on_frame: Callable[[], None] | None = None,
    extras: Ros1Extras = Ros1Extras(),
) -> dict[str, int]:
    """Write a ROS1 bag with JPEG images and odometry (and ``extras``); returns message counts per topic."""
    store = m.ros1_typestore()
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    counts = {topics.image: 0, topics.odom: 0}
    streams = [truth.camera.recv_ns, truth.odom.recv_ns]
    if extras.gps_topic is not None:
        assert truth.gps is not None  # a GPS topic is asked for logs with GPS only
        counts[extras.gps_topic] = 0
        streams.append(truth.gps.recv_ns)
    if extras.camera_info_topic is not None:
        counts[extras.camera_info_topic] = 0
    with Ros1Writer(tmp) as writer:
        c_img = writer.add_connection(topics.image, m.COMPRESSED_IMAGE, typestore=store)
        c_odom = writer.add_connection(topics.odom, m.ODOMETRY, typestore=store)
        c_gps = c_info = None
        if extras.gps_topic is not None:
            c_gps = writer.add_connection(extras.gps_topic, m.NAV_SAT_FIX, typestore=store)
        if extras.camera_info_topic is not None:
            c_info = writer.add_connection(extras.camera_info_topic, CAMERA_INFO, typestore=store)
        for recv_ns, rank, i in _events(*streams):
            if rank == 0:
                stamp = int(truth.camera.stamp_ns[i])
                if extras.sensor_yaw_rad is None:
                    image = _render(truth, renderer, stamp)
                else:
                    x, y, yaw = truth.poses.at(stamp)
                    yaw = yaw + extras.sensor_yaw_rad(np.array([stamp], dtype=np.int64))[0]
                    image = renderer.render(float(x), float(y), float(yaw), (stamp - truth.spec.t0_ns) * 1e-9)
                ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
                assert ok
                msg = m.compressed_image(store, stamp, i, extras.image_frame_id, jpeg.tobytes(), extras.image_format)
                writer.write(c_img, recv_ns, store.serialize_ros1(msg, m.COMPRESSED_IMAGE))
                counts[topics.image] += 1
                if c_info is not None:
                    info = camera_info_msg(store, stamp, i, extras.image_frame_id, renderer.camera)
                    writer.write(c_info, recv_ns, store.serialize_ros1(info, CAMERA_INFO))
                    counts[c_info.topic] += 1
                if on_frame:
                    on_frame()
            elif rank == 1:
                msg = (
                    _odom_msg(store, truth, i)
                    if extras.sensor_yaw_rad is None
                    else _rig_odom_msg(store, truth, i, extras.sensor_yaw_rad)
                )
                writer.write(c_odom, recv_ns, store.serialize_ros1(msg, m.ODOMETRY))
                counts[topics.odom] += 1
            else:
                assert c_gps is not None  # rank 2 is the GPS stream, there with its topic only
                fix, _ = _fleet_msg(store, truth, 2, i)
                writer.write(c_gps, recv_ns, store.serialize_ros1(fix, m.NAV_SAT_FIX))
                counts[c_gps.topic] += 1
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
        gps, lat, lon, status = truth.gps_fixes()
        fix = m.nav_sat_fix(store, int(gps.stamp_ns[i]), i, lat[i], lon[i], status[i], truth.spec.gps_sigma_m)
        return fix, m.NAV_SAT_FIX
    if rank == 3:
        assert truth.control is not None and truth.control_mode is not None  # a log with interventions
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
        assert truth.gps is not None and truth.control is not None  # a fleet segment has both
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
