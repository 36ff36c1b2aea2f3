"""The in-memory form every ingest adapter produces: one log's streams, without pixels.

Arrays are in the log's file order unless noted; times are integer ns on the stamp clock named by
``stamp_source`` ('header': message header stamps; 'receive': bag record times, the fallback).
Poses are in the log's odom frame (REP-103), yaw as read (wrapped). Images are not held here:
``FrameStream.index`` is the position of each message on the image topic in file order, which is
what the video stage counts when it re-reads the log.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fleetdata.schemas.problems import Problem


@dataclass(frozen=True)
class PoseStream:
    stamp_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    v_mps: np.ndarray
    w_radps: np.ndarray


@dataclass(frozen=True)
class FrameStream:
    stamp_ns: np.ndarray
    index: np.ndarray
    topic: str


@dataclass(frozen=True)
class GpsStream:
    stamp_ns: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    status: np.ndarray  # sensor_msgs/NavSatStatus: -1 no fix, >= 0 fix


@dataclass(frozen=True)
class ControlStream:
    stamp_ns: np.ndarray
    mode: np.ndarray  # 0 autonomous, 1 manual


@dataclass(frozen=True)
class RawLog:
    source: str  # dataset-relative identity, never an absolute path
    dataset: str
    robot_instance: str
    source_sha256: str
    stamp_source: str
    odom: PoseStream
    frames: FrameStream
    gps: GpsStream | None = None
    control: ControlStream | None = None
    topics: dict[str, str] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
