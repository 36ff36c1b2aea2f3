"""NVIDIA PhysicalAI-Autonomous-Vehicles: one 20 s clip as a log (front-wide camera + egomotion).

The release (Hugging Face ``nvidia/PhysicalAI-Autonomous-Vehicles``, devkit ``physical_ai_av``)
packs ~100 clips per chunk: ``features.csv`` names each feature's ``chunk_path`` and, for zipped
features, its members per clip. This reader reads a release whose chunk zips were unpacked each
into a folder of the zip's stem (``unzip X.chunk_NNNN.zip -d X.chunk_NNNN``), member names kept:

- the log (what a build spec's glob matches):
  ``camera/camera_front_wide_120fov/camera_front_wide_120fov.chunk_NNNN/<clip_id>.camera_front_wide_120fov.mp4``
  (H.264; the devkit's ``video`` member);
- beside it ``<clip_id>.camera_front_wide_120fov.timestamps.parquet`` (``frame_timestamps``):
  column ``timestamp`` int64, microseconds, one row per frame in presentation order, strictly
  increasing (the devkit's ``VideoReader`` rejects anything else);
- ``labels/egomotion/egomotion.chunk_NNNN/<clip_id>.egomotion.parquet``: ~100 Hz, ``timestamp``
  int64 microseconds; ``x, y, z`` metres and ``qx, qy, qz, qw`` (scalar LAST, as the devkit's
  ``Rotation.from_quat(df[["qx", "qy", "qz", "qw"]])``) the rig pose in the clip's anchor frame
  (rig frame at the clip start, yaw zeroed; x forward, y left, z up); ``vx, vy, vz`` m/s and
  ``ax, ay, az`` in the anchor frame, ``curvature`` 1/m;
- ``calibration/camera_intrinsics/camera_intrinsics.chunk_NNNN.parquet``: one row per
  (``clip_id``, ``camera_name``) (the pandas index the devkit ``.loc``\\ s), ``width``, ``height``
  (int64), ``cx``, ``cy``, ``fw_poly_0..4`` (angle rad -> radius px), ``bw_poly_0..4`` (radius px
  -> angle rad): the devkit's ``FThetaCameraModel``;
- ``calibration/sensor_extrinsics/sensor_extrinsics.chunk_NNNN.parquet``: one row per
  (``clip_id``, ``sensor_name``), ``qx, qy, qz, qw`` and ``x, y, z``: the sensor's pose in the rig
  frame (camera frame z forward, x right, y down -> rig), as the devkit's ``SensorExtrinsics``.

Records: ``egomotion`` -> ``PoseMsg`` stamped with its timestamp (x, y and the yaw of the
quaternion: the rig's planar pose in the anchor frame, REP-103; speed = the anchor-frame velocity
along the heading, yaw rate = curvature x speed), header = receive time (the release has one
clock). ``camera_front_wide_120fov`` -> one ``ImageMsg(kind='video', encoding='h264')`` per access
unit in decode order; its stamp is the timestamp row of the picture it holds, found from its
presentation time (frame number = (pts - first pts) / frame period, so B-frame streams map right);
its receive time is the latest stamp of the pictures decoded so far (a decoder has it then).
``release_calibration()``: :class:`~fleetdata.pipeline.video.camera.FTheta` from the intrinsics and
the mount from the extrinsics (base = rig frame: rear axle on the ground).

Not used: the other cameras, lidar, radar, z / roll / pitch, accelerations, ``vehicle_dimensions``,
offline calibrations and egomotion, blurred boxes, the clip index's splits.

Bad cases (quarantine reason): missing or unopenable MP4 ``unreadable``; truncated MP4: the frames
before the break, then ``unreadable`` (``LogBroken``); missing / unreadable timestamps or egomotion
table ``unreadable``; a table without a needed column ``wrong_schema``; timestamps not strictly
increasing ``stamp_order``; a frame beyond the end of the timestamps table (a table shorter than
the video) a ``BadMsg`` for that frame only; non-finite egomotion rows pass through as NaN poses
(the timeline's ``nan_pose``); missing calibration rows or tables, or an f-theta whose forward
polynomial is not increasing over the image, ``bad_calibration`` (raised by ``release_calibration``
as ``CalibrationError``, which the video stage reports so).
"""

from __future__ import annotations

import heapq
import math
import re
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path, PurePath

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fleetdata.pipeline.logs.errors import LogBroken, LogError
from fleetdata.pipeline.logs.messages import POSE_TYPE, VIDEO_TYPE, BadMsg, ImageMsg, PoseMsg, Record
from fleetdata.pipeline.logs.reader import LogReader
from fleetdata.pipeline.logs.video_file import VideoPacket, video_encoding, video_packets
from fleetdata.pipeline.video.calibration import CalibrationError
from fleetdata.pipeline.video.camera import CameraMount, FTheta

CAMERA = "camera_front_wide_120fov"
IMAGE_TOPIC, POSE_TOPIC = CAMERA, "egomotion"
POLY_DEGREE = 4  # the devkit's FThetaCameraModel.from_camera_row default
EGOMOTION_COLUMNS = ("timestamp", "x", "y", "qx", "qy", "qz", "qw", "vx", "vy", "curvature")
INTRINSICS_COLUMNS = (
    "width",
    "height",
    "cx",
    "cy",
    *(f"fw_poly_{i}" for i in range(POLY_DEGREE + 1)),
    *(f"bw_poly_{i}" for i in range(POLY_DEGREE + 1)),
)
EXTRINSICS_COLUMNS = ("qx", "qy", "qz", "qw", "x", "y", "z")
_CHUNK = re.compile(rf"^{CAMERA}\.(chunk_\d+)$")
_SUFFIX = f".{CAMERA}.mp4"

# Columns of the optical frame (x right, y down, z forward) in the camera body frame (x forward,
# y left, z up): CameraMount's fixed body <-> optical relation.
_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _parts(path: PurePath) -> tuple[PurePath, str, str]:
    """(release root, chunk name 'chunk_NNNN', clip id) of a front-camera MP4 path; ValueError when
    the path is not laid out so."""
    chunk = _CHUNK.match(path.parent.name)
    if not path.name.endswith(_SUFFIX) or chunk is None or path.parent.parent.name != CAMERA:
        raise ValueError(f"{path} is not camera/{CAMERA}/{CAMERA}.chunk_NNNN/<clip_id>{_SUFFIX}")
    return path.parents[3], chunk.group(1), path.name[: -len(_SUFFIX)]


def layout_paths(path: PurePath) -> dict[str, PurePath]:
    """Every file of the clip whose front-camera MP4 is ``path``, by devkit feature / member name."""
    root, chunk, clip = _parts(path)
    return {
        "video": path,
        "frame_timestamps": path.parent / f"{clip}.{CAMERA}.timestamps.parquet",
        "egomotion": root / "labels" / "egomotion" / f"egomotion.{chunk}" / f"{clip}.egomotion.parquet",
        "camera_intrinsics": root / "calibration" / "camera_intrinsics" / f"camera_intrinsics.{chunk}.parquet",
        "sensor_extrinsics": root / "calibration" / "sensor_extrinsics" / f"sensor_extrinsics.{chunk}.parquet",
    }


def companions(path: PurePath) -> tuple[PurePath, ...]:
    """The timestamps, egomotion and calibration tables of the clip (() for a path not laid out so:
    the reader then reports it)."""
    try:
        return tuple(p for k, p in layout_paths(PurePath(path)).items() if k != "video")
    except ValueError:
        return ()


def _table(path: Path, columns: tuple[str, ...], what: str, source: str) -> pa.Table:
    """The ``columns`` of a Parquet table (LogError: unreadable file, wrong_schema: a column missing)."""
    try:
        schema = pq.read_schema(path)
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise LogError("wrong_schema", f"{source}: {what} {path.name} has no column(s) {missing}")
        return pq.read_table(path, columns=list(columns))
    except LogError:
        raise
    except (OSError, ValueError, pa.ArrowException) as exc:
        raise LogError("unreadable", f"{source}: cannot read {what} {path.name}: {type(exc).__name__}: {exc}") from exc


def _column(table: pa.Table, name: str, dtype: type) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False).astype(dtype)


def yaw_of_quaternion(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """Heading (rotation about z of the rotated x axis) of scalar-last quaternions, radians."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _rotation(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """3x3 rotation matrix of a (normalised) scalar-last quaternion."""
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not n > 0 or not math.isfinite(n):
        raise ValueError(f"quaternion ({qx}, {qy}, {qz}, {qw}) has no rotation")
    x, y, z, w = qx / n, qy / n, qz / n, qw / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def mount_from_extrinsics(qx: float, qy: float, qz: float, qw: float, x: float, y: float, z: float) -> CameraMount:
    """The CameraMount of a camera whose optical frame has pose (quaternion, position) in the rig frame."""
    R_base_body = _rotation(qx, qy, qz, qw) @ _R_BODY_OPTICAL.T
    yaw = math.atan2(R_base_body[1, 0], R_base_body[0, 0])
    pitch = math.asin(max(-1.0, min(1.0, -R_base_body[2, 0])))
    roll = math.atan2(R_base_body[2, 1], R_base_body[2, 2])
    return CameraMount(float(x), float(y), float(z), roll, pitch, yaw)


def _frame_numbers(pts_ns: list[int | None]) -> list[int | None]:
    """Presentation frame number of each packet: (pts - first pts) / frame period, the period
    being the smallest gap between presentation times (a constant-rate stream, as the devkit
    assumes)."""
    known = sorted({p for p in pts_ns if p is not None})
    if not known:
        return [None] * len(pts_ns)
    gaps = np.diff(np.asarray(known, dtype=np.int64))
    period = float(gaps.min()) if gaps.size else 1.0
    return [None if p is None else int(round((p - known[0]) / period)) for p in pts_ns]


class PhysicalAiAvClip(LogReader):
    def __init__(self, path: Path, source: str, dataset=None):
        self.path, self.source = Path(path), source
        try:
            self._files = {k: Path(p) for k, p in layout_paths(self.path).items()}
        except ValueError as exc:
            raise LogError("unreadable", f"{source}: {exc}") from exc
        _, self._chunk, self.clip_id = _parts(self.path)
        if not self.path.is_file():
            raise LogError("unreadable", f"{source}: video {self.path.name} does not exist")
        self._encoding = video_encoding(self.path, source)
        self.topics = {IMAGE_TOPIC: VIDEO_TYPE, POSE_TOPIC: POSE_TYPE}

    def _frame_stamps_us(self) -> np.ndarray:
        table = _table(self._files["frame_timestamps"], ("timestamp",), "frame timestamps", self.source)
        stamps = _column(table, "timestamp", np.int64)
        if stamps.size > 1 and np.diff(stamps).min() <= 0:
            raise LogError(
                "stamp_order", f"{self.source}: {self._files['frame_timestamps'].name} is not strictly increasing"
            )
        return stamps

    def _poses(self) -> Iterator[tuple[int, PoseMsg]]:
        table = _table(self._files["egomotion"], EGOMOTION_COLUMNS, "egomotion", self.source)
        t_us = _column(table, "timestamp", np.int64)
        q = [_column(table, c, np.float64) for c in ("qx", "qy", "qz", "qw")]
        x, y, vx, vy, curvature = (_column(table, c, np.float64) for c in ("x", "y", "vx", "vy", "curvature"))
        yaw = yaw_of_quaternion(*q)
        v = vx * np.cos(yaw) + vy * np.sin(yaw)
        w = curvature * v
        for i in range(len(t_us)):
            t_ns = int(t_us[i]) * 1000
            yield t_ns, PoseMsg(t_ns, t_ns, float(x[i]), float(y[i]), float(yaw[i]), float(v[i]), float(w[i]))

    def _frames(self, stamps_us: np.ndarray) -> Iterator[tuple[int, ImageMsg | BadMsg]]:
        """(receive ns, record) per access unit, in decode order; LogBroken after the last one when
        the file breaks off."""
        packets: list[VideoPacket] = []
        broken: LogBroken | None = None
        try:
            packets.extend(video_packets(self.path, self.source))
        except LogBroken as exc:
            broken = exc  # the packets before the break are kept
        latest_ns = 0
        for index, (packet, number) in enumerate(zip(packets, _frame_numbers([p.pts_ns for p in packets]))):
            if number is None or not 0 <= number < len(stamps_us):
                cause = (
                    f"packet {index} of {self.path.name} has no presentation time"
                    if number is None
                    else f"frame {number} of {self.path.name} has no row in the {len(stamps_us)}-row timestamps table"
                )
                yield latest_ns, BadMsg("image", index, latest_ns, cause)
                continue
            header_ns = int(stamps_us[number]) * 1000
            latest_ns = max(latest_ns, header_ns)
            yield latest_ns, ImageMsg(index, header_ns, latest_ns, "video", self._encoding, packet.data)
        if broken is not None:
            raise LogBroken(str(broken), latest_ns or None)

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        role_of = {topic: role for role, topic in roles.items()}
        streams: list[Iterator[tuple[int, int, Record]]] = []
        if POSE_TOPIC in role_of:
            streams.append(((t, 0, rec) for t, rec in self._poses()))
        if IMAGE_TOPIC in role_of:
            stamps_us = self._frame_stamps_us()
            streams.append(((t, 1, rec) for t, rec in self._frames(stamps_us)))
        roles_by_rank = {
            rank: role_of[topic] for rank, topic in enumerate((POSE_TOPIC, IMAGE_TOPIC)) if topic in role_of
        }
        # One clock: merge the streams by time (the video's own order is kept).
        for _, rank, record in heapq.merge(*streams, key=lambda item: (item[0], item[1])):
            yield roles_by_rank[rank], record

    def release_calibration(self) -> dict:
        """{"camera": FTheta.to_dict(), "mount": CameraMount.to_dict()} of the front-wide camera;
        CalibrationError (bad_calibration) naming the table when it cannot be had."""
        intr = self._calibration_row("camera_intrinsics", "camera_name", INTRINSICS_COLUMNS)
        extr = self._calibration_row("sensor_extrinsics", "sensor_name", EXTRINSICS_COLUMNS)
        name = self._files["camera_intrinsics"].name
        try:
            camera = FTheta(
                int(intr["width"]),
                int(intr["height"]),
                float(intr["cx"]),
                float(intr["cy"]),
                tuple(float(intr[f"fw_poly_{i}"]) for i in range(POLY_DEGREE + 1)),
                tuple(float(intr[f"bw_poly_{i}"]) for i in range(POLY_DEGREE + 1)),
            )
            mount = mount_from_extrinsics(*(float(extr[c]) for c in EXTRINSICS_COLUMNS))
        except (ValueError, TypeError, OverflowError) as exc:
            raise CalibrationError(f"{self.source}: {CAMERA} calibration in {name}: {exc}") from exc
        _check_covers_image(camera, f"{self.source}: {CAMERA} in {name}")
        return {"camera": camera.to_dict(), "mount": mount.to_dict()}

    def _calibration_row(self, feature: str, key: str, columns: tuple[str, ...]) -> dict:
        path = self._files[feature]
        try:
            table = _table(path, ("clip_id", key, *columns), feature, self.source)
        except LogError as exc:
            raise CalibrationError(exc.detail) from exc
        mask = pc.and_(pc.equal(table.column("clip_id"), self.clip_id), pc.equal(table.column(key), CAMERA))
        rows = table.filter(mask).to_pylist()
        if len(rows) != 1:
            raise CalibrationError(f"{self.source}: {path.name} has {len(rows)} rows for ({self.clip_id}, {CAMERA})")
        return rows[0]


def _check_covers_image(camera: FTheta, what: str) -> None:
    """CalibrationError unless the forward polynomial increases out to every image corner (a lens
    that folds back inside the image maps two angles to one pixel radius)."""
    corners = np.array([[-0.5, -0.5], [camera.width - 0.5, -0.5], [-0.5, camera.height - 0.5]])
    corners = np.vstack([corners, [[camera.width - 0.5, camera.height - 0.5]]])
    r_corner = float(np.hypot(corners[:, 0] - camera.cx, corners[:, 1] - camera.cy).max())
    r_max = float(camera.radius_px(np.float64(camera.theta_max_rad)))
    if r_max < r_corner:
        raise CalibrationError(
            f"{what}: forward polynomial stops increasing at {math.degrees(camera.theta_max_rad):.1f} deg, "
            f"radius {r_max:.1f} px, inside the image (corner radius {r_corner:.1f} px)"
        )


READER = PhysicalAiAvClip
