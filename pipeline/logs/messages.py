"""The one table of message types the pipeline reads, and the typed records the log layer yields.

Roles and the message types each accepts (ROS 2 spelling; ROS 1 bags report the same names;
``foxglove.*``: Foxglove's own schemas in bare MCAP, JSON or protobuf, read by
:mod:`fleetdata.pipeline.logs.mcap_log`):

| role | message types |
|---|---|
| image | ``sensor_msgs/msg/CompressedImage`` (jpeg, png), ``sensor_msgs/msg/Image`` (raw, any ``encoding``), ``foxglove_msgs/msg/CompressedVideo`` (h264, h265); ``foxglove.CompressedImage``, ``foxglove.RawImage``, ``foxglove.CompressedVideo`` |
| odom | ``nav_msgs/msg/Odometry`` (pose + twist), ``geometry_msgs/msg/PoseStamped``, ``geometry_msgs/msg/PoseWithCovarianceStamped``, ``tf2_msgs/msg/TFMessage`` (one parent/child frame pair); ``foxglove.PoseInFrame``, ``foxglove.FrameTransform`` / ``foxglove.FrameTransforms`` (one parent/child frame pair) |
| gps | ``sensor_msgs/msg/NavSatFix``; ``foxglove.LocationFix`` (no fix status: a fix unless lat/lon is NaN) |
| control_mode | ``fleet_msgs/msg/ControlMode`` (``mode``), ``std_msgs/msg/UInt8`` (``data``; no header) |
| plan | ``nav_msgs/msg/Path`` |

Stamp rule (one for every stage): ``header_ns`` is the message header stamp, 0 where the type has
no header or the stamp is zero; ``recv_ns`` is the container's record time. A consumer picks one
clock per log with :func:`pick_clock` (header stamps, unless a required topic has none) and reads
times with :func:`stamp_on`; the log's ``stamp_source`` records which clock it used.

Poses are in the message's frame (the odom frame), REP-103, yaw from the quaternion (wrapped).
Velocities are NaN where the message type carries none (the ingest derives them from poses).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

VIDEO_TYPE = "foxglove_msgs/msg/CompressedVideo"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
RAW_TYPE = "sensor_msgs/msg/Image"
IMAGE_TYPES = frozenset({VIDEO_TYPE, COMPRESSED_TYPE, RAW_TYPE})
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
POSE_COV_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
FOXGLOVE_VIDEO_TYPE = "foxglove.CompressedVideo"
FOXGLOVE_COMPRESSED_TYPE = "foxglove.CompressedImage"
FOXGLOVE_RAW_TYPE = "foxglove.RawImage"
FOXGLOVE_POSE_TYPE = "foxglove.PoseInFrame"
FOXGLOVE_TF_TYPE = "foxglove.FrameTransform"
FOXGLOVE_TFS_TYPE = "foxglove.FrameTransforms"
FOXGLOVE_FIX_TYPE = "foxglove.LocationFix"
ROLE_TYPES: dict[str, frozenset[str]] = {
    "image": IMAGE_TYPES | {FOXGLOVE_VIDEO_TYPE, FOXGLOVE_COMPRESSED_TYPE, FOXGLOVE_RAW_TYPE},
    "odom": frozenset(
        {ODOMETRY_TYPE, POSE_TYPE, POSE_COV_TYPE, TF_TYPE, FOXGLOVE_POSE_TYPE, FOXGLOVE_TF_TYPE, FOXGLOVE_TFS_TYPE}
    ),
    "gps": frozenset({"sensor_msgs/msg/NavSatFix", FOXGLOVE_FIX_TYPE}),
    "control_mode": frozenset({"fleet_msgs/msg/ControlMode", "std_msgs/msg/UInt8"}),
    "plan": frozenset({"nav_msgs/msg/Path"}),
}
# CompressedVideo ``format`` values and the libavcodec decoder for each.
VideoCodec = Literal["h264", "hevc"]
VIDEO_FORMATS: dict[str, VideoCodec] = {"h264": "h264", "avc": "h264", "h265": "hevc", "hevc": "hevc"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True, eq=False)
class ImageMsg:
    """One message of the image topic. ``index``: its position on the topic in file order (what
    TIMELINE.frame_index counts). ``encoding``: h264 | h265 | jpeg | png | the raw ``encoding``
    string. ``data``: the payload bytes (compressed kinds) or the raw ``sensor_msgs/Image``
    message itself (``kind == 'raw'``); None when the caller did not want this still's pixels."""

    index: int
    header_ns: int
    recv_ns: int
    kind: str  # video | compressed | raw
    encoding: str
    data: Any = None


@dataclass(frozen=True)
class PoseMsg:
    header_ns: int
    recv_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float = float("nan")
    w_radps: float = float("nan")


@dataclass(frozen=True)
class GpsMsg:
    header_ns: int
    recv_ns: int
    lat_deg: float
    lon_deg: float
    status: int  # sensor_msgs/NavSatStatus: -1 no fix, >= 0 fix


@dataclass(frozen=True)
class ControlMsg:
    header_ns: int  # 0 for std_msgs/UInt8 (no header)
    recv_ns: int
    mode: int  # 0 autonomous, 1 manual


@dataclass(frozen=True, eq=False)
class PlanMsg:
    header_ns: int
    recv_ns: int
    frame_id: str
    pose_ns: np.ndarray  # int64 header stamps of the poses
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray


@dataclass(frozen=True)
class BadMsg:
    """One message that does not deserialise or convert, or that a reader withholds: it costs only
    itself. ``reason``: the quarantine reason it is filed under (a release reader may name its own,
    e.g. ``tracking_restart``)."""

    role: str
    index: int  # position on its topic in file order
    recv_ns: int
    cause: str
    reason: str = "undecodable_message"


Record = ImageMsg | PoseMsg | GpsMsg | ControlMsg | PlanMsg | BadMsg


def header_ns(stamp) -> int:
    """A ``builtin_interfaces/Time`` (sec, nanosec) as integer ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def yaw_of(q) -> float:
    """Heading (rad, wrapped) of a quaternion: rotation about z, REP-103."""
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


def pick_clock(*header_stamps: np.ndarray) -> str:
    """'header' unless one of the given topics has no header stamps at all ('receive')."""
    return "receive" if any(len(s) and not np.any(s) for s in header_stamps) else "header"


def stamp_on(clock: str, header: int | np.ndarray, recv: int | np.ndarray):
    """A message time on ``clock`` ('header' | 'receive'); header-less messages use receive time."""
    if clock == "receive":
        return recv
    return np.where(np.asarray(header) != 0, header, recv) if isinstance(header, np.ndarray) else (header or recv)


def still_encoding(data: bytes) -> str:
    """'png' or 'jpeg' from a compressed still's bytes (the ``format`` string is often wrong)."""
    return "png" if data[:8] == PNG_MAGIC else "jpeg"


def image_encoding(msgtype: str, msg) -> str:
    """The table's encoding name for an image message."""
    if msgtype == VIDEO_TYPE:
        return str(msg.format).lower()
    if msgtype == COMPRESSED_TYPE:
        return still_encoding(bytes(msg.data[:8]))
    return str(msg.encoding)


IMAGE_KIND = {VIDEO_TYPE: "video", COMPRESSED_TYPE: "compressed", RAW_TYPE: "raw"}


def image_msg(index: int, recv_ns: int, msgtype: str, msg) -> ImageMsg:
    """An ImageMsg from a deserialised image message."""
    kind = IMAGE_KIND[msgtype]
    stamp = msg.timestamp if msgtype == VIDEO_TYPE else msg.header.stamp
    data = msg if kind == "raw" else bytes(msg.data)
    return ImageMsg(index, header_ns(stamp), recv_ns, kind, image_encoding(msgtype, msg), data)


def pose_msgs(msgtype: str, msg, recv_ns: int, tf_frames: tuple[str, str] | None) -> list[PoseMsg]:
    """Pose records of one odometry-role message (a TFMessage gives one per matching transform)."""
    if msgtype == ODOMETRY_TYPE:
        p, tw = msg.pose.pose, msg.twist.twist
        return [
            PoseMsg(
                header_ns(msg.header.stamp),
                recv_ns,
                p.position.x,
                p.position.y,
                yaw_of(p.orientation),
                tw.linear.x,
                tw.angular.z,
            )
        ]
    if msgtype in (POSE_TYPE, POSE_COV_TYPE):
        p = msg.pose if msgtype == POSE_TYPE else msg.pose.pose
        return [PoseMsg(header_ns(msg.header.stamp), recv_ns, p.position.x, p.position.y, yaw_of(p.orientation))]
    if tf_frames is None:
        raise ValueError("a tf odometry topic needs the dataset's tf_frames (parent, child)")
    parent, child = (f.lstrip("/") for f in tf_frames)
    return [
        PoseMsg(
            header_ns(t.header.stamp),
            recv_ns,
            t.transform.translation.x,
            t.transform.translation.y,
            yaw_of(t.transform.rotation),
        )
        for t in msg.transforms
        if t.header.frame_id.lstrip("/") == parent and t.child_frame_id.lstrip("/") == child
    ]


def gps_msg(msg, recv_ns: int) -> GpsMsg:
    return GpsMsg(
        header_ns(msg.header.stamp), recv_ns, float(msg.latitude), float(msg.longitude), int(msg.status.status)
    )


def control_msg(msg, recv_ns: int) -> ControlMsg:
    if hasattr(msg, "header"):
        return ControlMsg(header_ns(msg.header.stamp), recv_ns, int(msg.mode))
    return ControlMsg(0, recv_ns, int(msg.data))


def plan_msg(msg, recv_ns: int) -> PlanMsg:
    poses = msg.poses
    return PlanMsg(
        header_ns(msg.header.stamp),
        recv_ns,
        str(msg.header.frame_id),
        np.array([header_ns(p.header.stamp) for p in poses], np.int64),
        np.array([p.pose.position.x for p in poses], np.float64),
        np.array([p.pose.position.y for p in poses], np.float64),
        np.array([yaw_of(p.pose.orientation) for p in poses], np.float64),
    )


def ros_records(
    role: str, msgtype: str, msg, recv_ns: int, index: int, tf_frames: tuple[str, str] | None
) -> Sequence[Record]:
    """The records of one deserialised ROS message of ``role`` (``index``: its position on its topic)."""
    if role == "image":
        return [image_msg(index, recv_ns, msgtype, msg)]
    if role == "odom":
        return pose_msgs(msgtype, msg, recv_ns, tf_frames)
    if role == "gps":
        return [gps_msg(msg, recv_ns)]
    if role == "control_mode":
        return [control_msg(msg, recv_ns)]
    return [plan_msg(msg, recv_ns)]
