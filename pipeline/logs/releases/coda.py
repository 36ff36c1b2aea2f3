"""CODa (UT Campus Object Dataset) release layout: one sequence of the file tree as a log.

The log's identity is a sequence's timestamp file ``<root>/timestamps/<seq>.txt`` (what a build
spec's glob matches, e.g. ``coda/timestamps/*.txt``); the reader finds the rest from ``<root>``
and ``<seq>`` with the devkit's own names (``helpers/constants.py``, ``helpers/sensors.py:
set_filename_by_prefix``, ``helpers/calibration.py``):

- ``timestamps/<seq>.txt``: one frame time per line, Unix seconds written ``"%10.6f"``
  (``helpers/bagdecoder.py: save_frame_ts``); the line index is the frame number. The os1 lidar
  triggers cam0/cam1, so this is each image's capture time. Parsed as exact decimals (a float64
  of 1.67e9 s does not hold microseconds) to int ns; blank lines are skipped as ``np.loadtxt``
  does.
- ``2d_rect/cam0/<seq>/2d_rect_cam0_<seq>_<frame>.jpg`` (``.png`` where the JPEG is absent: the
  devkit's ``DEFAULT_FILETYPES['2d_rect']``): the stereo-rectified left camera, the image
  ``cv2.initUndistortRectifyMap(K, D, R, P)`` makes (``helpers/geometry.py: rectify_image``), so
  it is a distortion-free pinhole with the intrinsics of ``P``, in the rectified frame ``R @``
  (raw cam0 frame). Yielded as JPEG/PNG stills (``kind='compressed'``), index = frame number,
  stamped (header and receive) with the frame's timestamp line. ``2d_raw``, cam1 and the other
  sensors are not read.
- ``poses/dense_global/<seq>.txt`` where it exists (globally optimised), else
  ``poses/dense/<seq>.txt`` (LeGO-LOAM, one row per frame; DATA_REPORT.md: sequences 8, 14 and
  15 only have these): rows ``ts x y z qw qx qy qz`` (seconds; metres; quaternion w first, as
  ``helpers/geometry.py: pose_to_homo`` reads it), the pose of the os1 lidar in the sequence's
  map frame (``LtoG = pose_to_homo(pose)  # lidar to global frame``, ``scripts/vis_annos_rviz.py``).
  Each row becomes the pose of the robot base: ``T_odom_base = T_base_os1 @ T_map_os1 @
  T_base_os1^-1``, i.e. the odom frame is the map frame moved onto the base (the base frame of
  the moment the lidar sat at the map origin: LeGO-LOAM's first pose, so odom starts at the
  base's first pose, z up), with ``T_base_os1`` from ``calib_os1_to_base.yaml``. PoseMsg carries
  x, y and the yaw of that transform (REP-103, the os1 frame is x forward, y left, z up); stamp =
  the row's ts. Velocities are not in the file (NaN: the ingest derives them).
- ``calibrations/<seq>/``: ``calib_cam0_intrinsics.yaml`` (ROS camera_info YAML:
  ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``,
  ``rectification_matrix``, ``projection_matrix``, each matrix ``{rows, cols, data}``),
  ``calib_os1_to_cam0.yaml`` and ``calib_os1_to_base.yaml`` (``extrinsic_matrix``: ``{rows: 4,
  cols: 4, data}`` or ``{R: {rows, cols, data}, T: [3]}``, as ``load_extrinsic_matrix`` reads
  both). ``A_to_B`` maps points of frame A into frame B (``p_cam0 = T_os1_to_cam0 @ p_os1``, as
  ``project_3dto2d_points`` applies it). :meth:`CodaLog.release_calibration` returns the
  rectified cam0 as ``PinholeRadtan`` (P's fx, fy, cx, cy; no distortion) and its mount on the
  base: ``T_base_rect = T_os1_to_base @ T_os1_to_cam0^-1 @ [R^T]`` as a ``CameraMount``. The other
  calibration files (cam1, vnav) are not read.

Topics (fixed names, what the dataset's ``topics:`` lists): ``cam0``
(``sensor_msgs/msg/CompressedImage``) and ``poses`` (``geometry_msgs/msg/PoseStamped``). Records
come in stamp order, a pose before the frame of the same stamp.

Bad input and what it costs:

- timestamp file missing or unreadable: ``LogError('unreadable')`` (it is the log);
- no ``2d_rect/cam0/<seq>`` folder: ``LogError('missing_topic')``; one frame's image missing or
  unreadable, or a timestamp line that is not a number: a ``BadMsg`` for that frame
  (``undecodable_message``; its ticks take a neighbour frame or a camera gap);
- a timestamp file shorter than the images: every timed frame is delivered, then ``LogBroken``
  (``unreadable``, naming how many images have no time);
- no pose file: ``LogError('missing_topic')``; an unreadable one: ``LogError('unreadable')``; a row
  without 8 numbers: a ``BadMsg`` for that row; a row with non-finite values or a zero quaternion:
  a NaN pose (the timeline drops it as ``nan_pose``);
- ``calib_os1_to_base.yaml`` missing or malformed when poses are read: ``LogError``
  (``missing_calibration`` / ``bad_calibration``: the poses cannot be put on the base);
- camera calibration files missing or malformed: :class:`MissingCalibrationError` /
  ``CalibrationError`` from ``release_calibration`` (the video stage quarantines the log's
  episodes as ``missing_calibration`` / ``bad_calibration``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from decimal import Decimal, InvalidOperation
from pathlib import Path, PurePath

import numpy as np
import yaml

from fleetdata.pipeline.logs.errors import LogBroken, LogError
from fleetdata.pipeline.logs.messages import (
    COMPRESSED_TYPE,
    POSE_TYPE,
    BadMsg,
    ImageMsg,
    PoseMsg,
    Record,
    still_encoding,
)
from fleetdata.pipeline.logs.reader import LogReader
from fleetdata.pipeline.video.calibration import CalibrationError, MissingCalibrationError
from fleetdata.pipeline.video.camera import CameraMount, PinholeRadtan

IMAGE_TOPIC, POSE_TOPIC = "cam0", "poses"
CAMERA = "cam0"
POSE_DIRS = ("poses/dense_global", "poses/dense")  # preferred first (DATA_REPORT.md, "Poses")
INTRINSICS_FILE = "calib_cam0_intrinsics.yaml"
OS1_TO_CAM_FILE = "calib_os1_to_cam0.yaml"
OS1_TO_BASE_FILE = "calib_os1_to_base.yaml"
IMAGE_SUFFIXES = (".jpg", ".png")  # DATA_REPORT.md says jpg; the devkit's DEFAULT_FILETYPES says png
POSE_COLUMNS = 8  # ts x y z qw qx qy qz


def sequence_root(path: PurePath) -> tuple[PurePath, str]:
    """(CODa root, sequence name) of a log identity ``<root>/timestamps/<seq>.txt``."""
    return path.parent.parent, path.stem


def image_name(seq: str, frame: int, suffix: str = ".jpg") -> str:
    """``2d_rect_cam0_<seq>_<frame>.jpg``: the devkit's ``set_filename_by_prefix('2d_rect', 'cam0', ...)``."""
    return f"2d_rect_{CAMERA}_{seq}_{frame}{suffix}"


def companions(path: PurePath) -> tuple[PurePath, ...]:
    """The image folder, both pose files and the calibration folder of the sequence at ``path``."""
    root, seq = sequence_root(path)
    return (
        root / "2d_rect" / CAMERA / seq,
        *(root / d / f"{seq}.txt" for d in POSE_DIRS),
        root / "calibrations" / seq,
    )


def stamp_ns(text: str) -> int:
    """Decimal seconds (``"1673884185.589118"``) as exact int ns; ValueError for anything else."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise ValueError(f"{text!r} is not a number") from None
    if not value.is_finite():
        raise ValueError(f"{text!r} is not a finite time")
    return int((value * 1_000_000_000).to_integral_value())


def _matrix(block, where: str) -> np.ndarray:
    """A ``{rows, cols, data}`` block as a float64 matrix."""
    return np.asarray(block["data"], dtype=np.float64).reshape(int(block["rows"]), int(block["cols"]))


def extrinsic_matrix(path: Path) -> np.ndarray:
    """4x4 homogeneous matrix of a CODa extrinsic file, as ``helpers/calibration.py:
    load_extrinsic_matrix`` reads it (``R`` + ``T`` keys, or ``rows``/``cols``/``data``).
    Raises OSError (absent, unreadable) or CalibrationError (malformed), naming the file."""
    with path.open("r", encoding="utf-8") as fh:
        text = fh.read()
    try:
        block = yaml.safe_load(text)["extrinsic_matrix"]
        if "R" in block and "T" in block:
            T = np.eye(4)
            T[:3, :3] = _matrix(block["R"], str(path))
            T[:3, 3] = np.asarray(block["T"], dtype=np.float64).reshape(3)
        else:
            T = _matrix(block, str(path))
    except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CalibrationError(f"{path}: not a CODa extrinsic file ({type(exc).__name__}: {exc})") from exc
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-3:
        raise CalibrationError(f"{path}: extrinsic_matrix is not a finite 4x4 rigid transform")
    return T


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest to ``R`` (files print matrices with 7 decimals: not exactly orthonormal)."""
    u, _, vt = np.linalg.svd(R)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def mount_from_matrix(T_base_optical: np.ndarray) -> CameraMount:
    """The ``CameraMount`` whose ``T_base_optical()`` is ``T_base_optical`` (4x4, optical frame z
    forward, x right, y down): body x = optical z, body y = -optical x, body z = -optical y, and
    R_base_body = Rz(yaw) Ry(pitch) Rx(roll)."""
    R_opt = _nearest_rotation(T_base_optical[:3, :3])
    R = np.stack([R_opt[:, 2], -R_opt[:, 0], -R_opt[:, 1]], axis=1)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll, yaw = math.atan2(R[2, 1], R[2, 2]), math.atan2(R[1, 0], R[0, 0])
    x, y, z = (float(v) for v in T_base_optical[:3, 3])
    return CameraMount(x, y, z, roll, pitch, yaw)


def quaternion_matrix(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """3x3 rotation of a (w, x, y, z) quaternion, normalised (NaN for a zero or non-finite one)."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not (n > 0 and math.isfinite(n)):
        return np.full((3, 3), np.nan)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def base_pose(row: np.ndarray, T_base_os1: np.ndarray, T_os1_base: np.ndarray) -> tuple[float, float, float]:
    """(x_m, y_m, yaw_rad) of the base in the odom frame from one pose row's 7 values
    (x y z qw qx qy qz: the os1 in the map frame); see the module docstring."""
    T = np.eye(4)
    T[:3, :3] = quaternion_matrix(*row[3:7])
    T[:3, 3] = row[:3]
    B = T_base_os1 @ T @ T_os1_base
    return float(B[0, 3]), float(B[1, 3]), math.atan2(B[1, 0], B[0, 0])


class CodaLog(LogReader):
    """One CODa sequence (see the module docstring)."""

    def __init__(self, path: Path, source: str, dataset=None):
        self.path, self.source = Path(path), source
        root, self.seq = sequence_root(self.path)
        self.root = Path(root)
        self.image_dir = self.root / "2d_rect" / CAMERA / self.seq
        self.calib_dir = self.root / "calibrations" / self.seq
        try:
            lines = self.path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise LogError(
                "unreadable", f"{source}: cannot read {self.path.name}: {type(exc).__name__}: {exc}"
            ) from exc
        self._frame_ns: list[int | str] = []  # int ns, or why the line is no time
        for line in (ln.strip() for ln in lines):
            if line and not line.startswith("#"):
                try:
                    self._frame_ns.append(stamp_ns(line))
                except ValueError as exc:
                    self._frame_ns.append(str(exc))
        if not self.image_dir.is_dir():
            raise LogError("missing_topic", f"{source}: no image folder 2d_rect/{CAMERA}/{self.seq} under {self.root}")
        self._image_frames = self._list_images()
        self.pose_path = next(
            (p for p in (self.root / d / f"{self.seq}.txt" for d in POSE_DIRS) if p.exists()),
            None,
        )
        self.topics = {IMAGE_TOPIC: COMPRESSED_TYPE, POSE_TOPIC: POSE_TYPE}

    def _list_images(self) -> dict[int, Path]:
        """frame number -> image file (the JPEG where both exist) in the sequence's image folder."""
        prefix = f"2d_rect_{CAMERA}_{self.seq}_"
        frames: dict[int, Path] = {}
        try:
            entries = sorted(self.image_dir.iterdir())
        except OSError as exc:
            raise LogError("unreadable", f"{self.source}: cannot list {self.image_dir}: {exc}") from exc
        for p in entries:
            number = p.stem[len(prefix) :]
            if p.suffix in IMAGE_SUFFIXES and p.stem.startswith(prefix) and number.isdigit():
                if int(number) not in frames or p.suffix == IMAGE_SUFFIXES[0]:
                    frames[int(number)] = p
        return frames

    def _pose_rows(self) -> list[tuple[int, np.ndarray] | str]:
        """Per pose row: (stamp ns, its 7 values), or why it is malformed."""
        if self.pose_path is None:
            raise LogError(
                "missing_topic",
                f"{self.source}: no pose file {' or '.join(f'{d}/{self.seq}.txt' for d in POSE_DIRS)} in {self.root}",
            )
        try:
            lines = self.pose_path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise LogError(
                "unreadable", f"{self.source}: cannot read {self.pose_path}: {type(exc).__name__}: {exc}"
            ) from exc
        rows: list[tuple[int, np.ndarray] | str] = []
        for line in (ln.strip() for ln in lines):
            if not line or line.startswith("#"):
                continue
            fields = line.split()
            if len(fields) != POSE_COLUMNS:
                rows.append(f"has {len(fields)} fields, not {POSE_COLUMNS} (ts x y z qw qx qy qz)")
                continue
            try:
                rows.append((stamp_ns(fields[0]), np.array([float(f) for f in fields[1:]], dtype=np.float64)))
            except ValueError as exc:
                rows.append(f"is not numbers ({exc})")
        return rows

    def _os1_to_base(self) -> np.ndarray:
        path = self.calib_dir / OS1_TO_BASE_FILE
        try:
            return extrinsic_matrix(path)
        except OSError as exc:
            raise LogError(
                "missing_calibration" if not path.exists() else "unreadable",
                f"{self.source}: poses are of the os1 and {path} cannot be read to put them on the base "
                f"({type(exc).__name__}: {exc})",
            ) from exc
        except CalibrationError as exc:
            raise LogError("bad_calibration", f"{self.source}: {exc}") from exc

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        role_of = {topic: role for role, topic in roles.items()}
        events: list[tuple[int, int, int]] = []  # (stamp ns, 0 pose | 1 image, row or frame)
        rows: list = []
        if POSE_TOPIC in role_of:
            T_base_os1 = self._os1_to_base()
            T_os1_base = np.linalg.inv(T_base_os1)
            rows = self._pose_rows()
            last = 0
            for k, row in enumerate(rows):
                last = row[0] if isinstance(row, tuple) else last  # a malformed row keeps its place
                events.append((last, 0, k))
        if IMAGE_TOPIC in role_of:
            last = 0
            for i, t in enumerate(self._frame_ns):
                last = t if isinstance(t, int) else last
                events.append((last, 1, i))
        events.sort()
        for t_ns, kind, k in events:
            if kind == 0:
                row = rows[k]
                if isinstance(row, str):
                    assert self.pose_path is not None  # the rows were read from it
                    yield (
                        role_of[POSE_TOPIC],
                        BadMsg(role_of[POSE_TOPIC], k, t_ns, f"{self.pose_path.name} row {k} {row}"),
                    )
                    continue
                x, y, yaw = base_pose(row[1], T_base_os1, T_os1_base)
                yield role_of[POSE_TOPIC], PoseMsg(row[0], row[0], x, y, yaw)
            else:
                yield role_of[IMAGE_TOPIC], self._image(k, t_ns, want_image)
        if IMAGE_TOPIC in role_of:
            untimed = sorted(f for f in self._image_frames if f >= len(self._frame_ns))
            if untimed:
                raise LogBroken(
                    f"{self.source}: timestamps/{self.seq}.txt has {len(self._frame_ns)} frames but "
                    f"2d_rect/{CAMERA}/{self.seq} holds {len(untimed)} images after them (frames "
                    f"{untimed[0]}..{untimed[-1]}) that have no time",
                    events[-1][0] if events else None,
                )

    def _image(self, i: int, t_ns: int, want_image: Callable[[int], bool] | None) -> ImageMsg | BadMsg:
        stamp = self._frame_ns[i]
        if isinstance(stamp, str):
            return BadMsg("image", i, t_ns, f"timestamps/{self.seq}.txt line {i}: {stamp}")
        if want_image is not None and not want_image(i):
            return ImageMsg(i, stamp, stamp, "compressed", "")
        path = self._image_frames.get(i)
        if path is None:
            return BadMsg("image", i, stamp, f"{image_name(self.seq, i)} is missing from 2d_rect/{CAMERA}/{self.seq}")
        try:
            data = path.read_bytes()
        except OSError as exc:
            return BadMsg("image", i, stamp, f"{path.name} cannot be read ({type(exc).__name__}: {exc})")
        return ImageMsg(i, stamp, stamp, "compressed", still_encoding(data), data)

    def release_calibration(self) -> dict:
        """The rectified cam0 and its mount on the base (module docstring); MissingCalibrationError
        or CalibrationError naming the file otherwise."""
        intrinsics = self.calib_dir / INTRINSICS_FILE
        try:
            with intrinsics.open("r", encoding="utf-8") as fh:
                text = fh.read()
            T_cam_os1 = extrinsic_matrix(self.calib_dir / OS1_TO_CAM_FILE)
            T_base_os1 = extrinsic_matrix(self.calib_dir / OS1_TO_BASE_FILE)
        except FileNotFoundError as exc:
            raise MissingCalibrationError(f"{exc.filename}: the sequence's calibration file is missing") from exc
        except OSError as exc:
            raise CalibrationError(f"{exc.filename}: cannot be read ({type(exc).__name__}: {exc})") from exc
        try:
            doc = yaml.safe_load(text)
            width, height = int(doc["image_width"]), int(doc["image_height"])
            P = _matrix(doc["projection_matrix"], str(intrinsics))
            R_rect = _matrix(doc["rectification_matrix"], str(intrinsics))
            if (
                P.shape != (3, 4)
                or R_rect.shape != (3, 3)
                or not (np.all(np.isfinite(P)) and np.all(np.isfinite(R_rect)))
            ):
                raise ValueError("projection_matrix must be 3x4 and rectification_matrix 3x3, finite")
            camera = PinholeRadtan(width, height, float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2]))
        except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise CalibrationError(
                f"{intrinsics}: not a camera_info YAML of a rectified camera ({type(exc).__name__}: {exc})"
            ) from exc
        T_rect_cam = np.eye(4)
        T_rect_cam[:3, :3] = _nearest_rotation(R_rect)
        T_base_rect = T_base_os1 @ np.linalg.inv(T_cam_os1) @ T_rect_cam.T
        return {"camera": camera.to_dict(), "mount": mount_from_matrix(T_base_rect).to_dict()}


READER = CodaLog
