"""ROS message construction for synthetic logs, for ROS1 (noetic) and ROS2 (humble) typestores.

Fleet-specific types that are not in the stock typestores are defined here from their .msg text:
``foxglove_msgs/msg/CompressedVideo`` (as published by Foxglove's schemas) and the fleet's
``fleet_msgs/msg/ControlMode``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

COMPRESSED_VIDEO_MSG = """builtin_interfaces/Time timestamp
string frame_id
uint8[] data
string format
"""
CONTROL_MODE_MSG = """std_msgs/Header header
uint8 mode
uint8 AUTONOMOUS=0
uint8 MANUAL=1
"""
COMPRESSED_VIDEO = "foxglove_msgs/msg/CompressedVideo"
CONTROL_MODE = "fleet_msgs/msg/ControlMode"
ODOMETRY = "nav_msgs/msg/Odometry"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
PATH = "nav_msgs/msg/Path"


@lru_cache(maxsize=None)
def ros1_typestore() -> Typestore:
    return get_typestore(Stores.ROS1_NOETIC)


@lru_cache(maxsize=None)
def ros2_typestore() -> Typestore:
    """ROS2 humble types plus the fleet's custom ones."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = get_types_from_msg(COMPRESSED_VIDEO_MSG, COMPRESSED_VIDEO)
    types.update(get_types_from_msg(CONTROL_MODE_MSG, CONTROL_MODE))
    store.register(types)
    return store


def _time(store: Typestore, t_ns: int):
    return store.types["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def header(store: Typestore, t_ns: int, frame_id: str, seq: int = 0):
    cls = store.types["std_msgs/msg/Header"]
    # rosbags' generated types are dataclasses; its stubs type them as the MsgType protocol only.
    if "seq" in cls.__dataclass_fields__:  # type: ignore[attr-defined]
        return cls(seq=seq, stamp=_time(store, t_ns), frame_id=frame_id)
    return cls(stamp=_time(store, t_ns), frame_id=frame_id)


def _pose(store: Typestore, x_m: float, y_m: float, yaw_rad: float):
    t = store.types
    return t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(x_m), y=float(y_m), z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=float(np.sin(yaw_rad / 2)), w=float(np.cos(yaw_rad / 2))
        ),
    )


def odometry(
    store: Typestore, t_ns: int, seq: int, x_m: float, y_m: float, yaw_rad: float, v_mps: float, w_radps: float
):
    t = store.types
    cov = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4]).ravel()
    twist = t["geometry_msgs/msg/Twist"](
        linear=t["geometry_msgs/msg/Vector3"](x=float(v_mps), y=0.0, z=0.0),
        angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(w_radps)),
    )
    return t[ODOMETRY](
        header=header(store, t_ns, "odom", seq),
        child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(store, x_m, y_m, yaw_rad), covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
    )


def compressed_image(store: Typestore, t_ns: int, seq: int, frame_id: str, data: bytes, fmt: str):
    return store.types[COMPRESSED_IMAGE](
        header=header(store, t_ns, frame_id, seq), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
    )


def compressed_video(store: Typestore, t_ns: int, frame_id: str, data: bytes):
    return store.types[COMPRESSED_VIDEO](
        timestamp=_time(store, t_ns), frame_id=frame_id, data=np.frombuffer(data, dtype=np.uint8), format="h264"
    )


def nav_sat_fix(store: Typestore, t_ns: int, seq: int, lat_deg: float, lon_deg: float, status: int, sigma_m: float):
    t = store.types
    return t[NAV_SAT_FIX](
        header=header(store, t_ns, "gps", seq),
        status=t["sensor_msgs/msg/NavSatStatus"](status=int(status), service=1),
        latitude=float(lat_deg),
        longitude=float(lon_deg),
        altitude=150.0,
        position_covariance=np.diag([sigma_m**2, sigma_m**2, (2 * sigma_m) ** 2]).ravel(),
        position_covariance_type=2,
    )


def control_mode(store: Typestore, t_ns: int, mode: int):
    return store.types[CONTROL_MODE](header=header(store, t_ns, "base_link"), mode=int(mode))


def path(store: Typestore, stamp_ns: int, t_ns: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray):
    t = store.types
    poses = [
        t["geometry_msgs/msg/PoseStamped"](header=header(store, int(ti), "odom"), pose=_pose(store, xi, yi, qi))
        for ti, xi, yi, qi in zip(t_ns, x_m, y_m, yaw_rad)
    ]
    return t[PATH](header=header(store, stamp_ns, "odom"), poses=poses)
