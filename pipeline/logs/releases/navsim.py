"""NAVSIM / OpenScene logs: one pickle of 2 Hz frame dicts per nuPlan log, plus its CAM_F0 JPEGs.

Layout (NAVSIM's ``$OPENSCENE_DATA_ROOT``, as ``navsim/common/dataloader.py`` and OpenScene's
``create_openscene_metadata.py`` make and read it)::

    navsim_logs/<split>/<log_name>.pkl                 the log (its identity: what the glob matches)
    sensor_blobs/<split>/<log_name>/CAM_F0/<hex>.jpg   front camera, 1920x1080 JPEG in the release

The pickle is a ``list`` of ``dict``, one per key frame (every 10th nuPlan lidar sweep: 2 Hz),
in time order. Keys read (the rest, e.g. ``anns``, ``lidar_path``, ``roadblock_ids``, the other
seven cameras, is not used):

- ``timestamp``: int, microseconds since the Unix epoch (the lidar sweep's time; the CAM_F0 image
  is the one nuPlan matched to that sweep, its own capture time, tens of ms away, is not in the
  pickle). Both the pose and the image are stamped with it (header and receive time alike).
- ``ego2global_translation`` (x, y, z metres in the map's UTM-like frame: x east, y north) and
  ``ego2global_rotation`` (quaternion **w, x, y, z**: the devkit builds ``Quaternion(*rotation)``
  with pyquaternion). The ego frame is nuPlan's rear-axle frame (x forward, y left, z up).
  Heading = ``Quaternion(*rotation).yaw_pitch_roll[0]`` exactly as the devkit reads it
  (``Scene._build_ego_status``): pyquaternion's z-y'-x'' yaw of the normalised quaternion,
  ``atan2(2 (w z - x y), 1 - 2 (y^2 + z^2))``. Poses are yielded in a local odom frame: the
  global frame translated so the first finite position is the origin (axes kept: x east, y north,
  REP-103), so the numbers stay small.
- ``ego_dynamic_state`` [vx, vy, ax, ay] (ego frame, m/s, m/s^2) -> forward speed ``vx``;
  ``can_bus[15]`` (angular_rate_z, rad/s) -> yaw rate. Used only when every frame carries both;
  otherwise the ingest derives velocities from the poses.
- ``cams['CAM_F0']``: ``data_path`` (relative to ``sensor_blobs/<split>/``), ``cam_intrinsic``
  (3x3 K, pixels), ``distortion`` (OpenCV plumb_bob k1, k2, p1, p2, k3, from nuPlan's camera
  table), ``sensor2lidar_rotation`` (3x3) / ``sensor2lidar_translation`` (3): despite the name,
  nuPlan's camera extrinsic relative to the EGO frame (OpenScene copies the camera table's
  ``translation``/``rotation`` into these keys; nuplan-devkit's ``Image.boxes`` maps ego -> camera
  with ``camera.trans_matrix_inv``; the merged point cloud NAVSIM projects with them is in the ego
  frame), mapping optical-frame points (z forward, x right, y down) into the ego frame:
  ``p_ego = R p_cam + t``. ``lidar2ego_*`` is therefore not composed in.

Topics: ``CAM_F0`` (``sensor_msgs/msg/CompressedImage``: the JPEG bytes; index = position of the
frame in the list) and ``ego_pose`` (``geometry_msgs/msg/PoseStamped``), pose before image per
frame, in list order. ``release_calibration()``: the first frame's CAM_F0 intrinsics, distortion
and extrinsic as a ``pinhole_radtan`` camera with its mount on the ego frame (the release carries
no image size: it is read from the first readable CAM_F0 JPEG's header).

Bad cases: a truncated or otherwise unreadable pickle is ``unreadable``; a pickle that is not a
non-empty list of dicts, or whose frames all lack the pose keys or all lack ``cams['CAM_F0']
['data_path']``, is ``wrong_schema``; a frame whose pose or image fields are missing or malformed
is a ``BadMsg`` for that record only (``undecodable_message`` at ingest); a missing or unreadable
JPEG is a ``BadMsg`` for its frame (its ticks lose the frame: at 2 Hz that is a ``camera_gap``
that splits the episode there, as for a GNM folder; no readable JPEG at all is the ingest's
``missing_topic``); NaN poses pass through to the ingest's ``nan_pose`` (and, at 2 Hz, the 1 s
hole is an ``odom_gap`` split); a CAM_F0 calibration that does not parse, or no readable JPEG to size it, is
``bad_calibration`` at the video stage.

Fingerprint: the companion is the folder ``sensor_blobs/<split>/<log_name>/CAM_F0`` (derived from
the pickle's path alone; the JPEG names are tokens only the pickle holds), so the build's hash
covers every CAM_F0 JPEG the release puts for this log; a ``data_path`` pointing elsewhere is
read but not hashed. A build spec's glob should therefore start at the release root
(``navsim_logs/*/*.pkl``) so that the companion lies under the source root too.
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePath

import numpy as np
import simplejpeg

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogError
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
from fleetdata.pipeline.video.calibration import CalibrationError
from fleetdata.pipeline.video.camera import CameraMount, PinholeRadtan

IMAGE_TOPIC, POSE_TOPIC = "CAM_F0", "ego_pose"
US_NS = 1_000
POSE_KEYS = ("timestamp", "ego2global_translation", "ego2global_rotation")
# Optical frame (z forward, x right, y down) -> camera body frame (x forward, y left, z up).
_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def companions(path: PurePath) -> tuple[PurePath, ...]:
    """``navsim_logs/<split>/<log>.pkl`` -> (``sensor_blobs/<split>/<log>/CAM_F0``,)."""
    return (blobs_root(path) / path.stem / IMAGE_TOPIC,)


def blobs_root(path: PurePath) -> PurePath:
    """``sensor_blobs/<split>`` beside the ``navsim_logs`` folder of the pickle at ``path``."""
    return path.parent.parent.parent / "sensor_blobs" / path.parent.name


def devkit_yaw(q_wxyz) -> float:
    """``pyquaternion.Quaternion(*q_wxyz).yaw_pitch_roll[0]`` (what the devkit calls the heading)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        return float("nan")
    w, x, y, z = w / n, x / n, y / n, z / n
    return math.atan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z))


def mount_from_extrinsic(rotation: np.ndarray, translation: np.ndarray) -> CameraMount:
    """The :class:`CameraMount` whose ``T_base_optical`` is (rotation, translation): optical-frame
    points to the base (ego) frame. Roll-pitch-yaw from R_base_body = R @ R_body_optical^T."""
    r = np.asarray(rotation, np.float64).reshape(3, 3) @ _R_BODY_OPTICAL.T
    t = np.asarray(translation, np.float64).reshape(3)
    return CameraMount(
        float(t[0]),
        float(t[1]),
        float(t[2]),
        roll_rad=math.atan2(r[2, 1], r[2, 2]),
        pitch_rad=math.asin(max(-1.0, min(1.0, -r[2, 0]))),
        yaw_rad=math.atan2(r[1, 0], r[0, 0]),
    )


@dataclass(frozen=True)
class _Frame:
    """One frame dict, parsed: ``t_ns`` 0 when its stamp is unusable; ``pose`` (x, y, yaw) global
    or the cause it is not usable; ``data_path`` or the cause; ``v_mps``/``w_radps`` None when absent."""

    t_ns: int
    pose: tuple[float, float, float] | str
    data_path: str | None
    image_cause: str
    v_mps: float | None
    w_radps: float | None


def _floats(value, n: int) -> np.ndarray:
    """``value`` as a flat float64 array of exactly ``n`` entries; ValueError otherwise."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size != n:
        raise ValueError(f"expected {n} numbers, got {arr.size}")
    return arr


def _stamp_ns(frame: dict) -> int:
    t_us = frame.get("timestamp")
    if isinstance(t_us, bool) or not isinstance(t_us, int | np.integer) or not 0 < int(t_us) < 2**63 // US_NS:
        return 0
    return int(t_us) * US_NS


def _parse(frame: dict) -> _Frame:
    t_ns = _stamp_ns(frame)
    pose: tuple[float, float, float] | str
    if not t_ns:
        pose = f"timestamp {frame.get('timestamp')!r} is not positive integer microseconds"
    elif any(k not in frame for k in POSE_KEYS):
        pose = f"missing key(s) {[k for k in POSE_KEYS if k not in frame]}"
    else:
        try:
            xyz, q = _floats(frame["ego2global_translation"], 3), _floats(frame["ego2global_rotation"], 4)
            pose = (float(xyz[0]), float(xyz[1]), devkit_yaw(q))
        except (ValueError, TypeError) as exc:
            pose = f"ego2global_* do not convert ({type(exc).__name__}: {exc})"
    cam = frame.get("cams")
    cam = cam.get(IMAGE_TOPIC) if isinstance(cam, dict) else None
    data_path = cam.get("data_path") if isinstance(cam, dict) else None
    cause = ""
    if not isinstance(data_path, str) or not data_path:
        data_path, cause = None, f"no cams['{IMAGE_TOPIC}']['data_path']"
    elif not t_ns:
        cause = f"timestamp {frame.get('timestamp')!r} is not positive integer microseconds"
    v = w = None
    try:
        v = float(_floats(frame["ego_dynamic_state"], 4)[0])
        w = float(np.asarray(frame["can_bus"], dtype=np.float64).reshape(-1)[15])
    except (KeyError, IndexError, ValueError, TypeError):
        v = w = None
    return _Frame(t_ns, pose, data_path, cause, v, w)


def _load(path: Path, source: str) -> list:
    try:
        with path.open("rb") as fh:
            data = pickle.load(fh)  # noqa: S301 - the release's own format; sources are trusted inputs
    except (*READ_ERRORS, pickle.UnpicklingError, TypeError, AttributeError, ImportError) as exc:
        raise LogError("unreadable", f"{source}: cannot read the pickle: {type(exc).__name__}: {exc}") from exc
    if not isinstance(data, list) or not data:
        raise LogError("wrong_schema", f"{source}: expected a non-empty list of frame dicts, got {type(data).__name__}")
    kinds = {type(f).__name__ for f in data if not isinstance(f, dict)}
    if kinds:
        raise LogError("wrong_schema", f"{source}: the frame list holds non-dict entries ({sorted(kinds)})")
    return data


class NavsimLog(LogReader):
    def __init__(self, path: Path, source: str, dataset=None):
        self.path, self.source = Path(path), source
        self._raw = _load(self.path, source)
        self._frames = [_parse(f) for f in self._raw]
        if not any(all(k in f for k in POSE_KEYS) for f in self._raw):
            raise LogError("wrong_schema", f"{source}: no frame has the pose keys {list(POSE_KEYS)}")
        if all(f.data_path is None for f in self._frames):
            raise LogError("wrong_schema", f"{source}: no frame has cams['{IMAGE_TOPIC}']['data_path']")
        self._blobs = Path(blobs_root(self.path))
        finite = [f.pose for f in self._frames if not isinstance(f.pose, str) and math.isfinite(f.pose[0] + f.pose[1])]
        self._origin = (finite[0][0], finite[0][1]) if finite else (0.0, 0.0)
        # The release's velocities only when every frame has them: a mix would leave NaN twists.
        self._velocities = all(f.v_mps is not None for f in self._frames)
        self.topics = {IMAGE_TOPIC: COMPRESSED_TYPE, POSE_TOPIC: POSE_TYPE}

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        role_of = {topic: role for role, topic in roles.items()}
        for i, frame in enumerate(self._frames):
            if POSE_TOPIC in role_of:
                yield role_of[POSE_TOPIC], self._pose(i, frame, role_of[POSE_TOPIC])
            if IMAGE_TOPIC in role_of:
                yield role_of[IMAGE_TOPIC], self._image(i, frame, role_of[IMAGE_TOPIC], want_image)

    def _pose(self, i: int, frame: _Frame, role: str) -> PoseMsg | BadMsg:
        if isinstance(frame.pose, str):
            return BadMsg(role, i, frame.t_ns, f"frame {i}: {frame.pose}")
        x, y, yaw = frame.pose
        v, w = math.nan, math.nan
        if self._velocities and frame.v_mps is not None and frame.w_radps is not None:  # _parse sets both or neither
            v, w = frame.v_mps, frame.w_radps
        return PoseMsg(frame.t_ns, frame.t_ns, x - self._origin[0], y - self._origin[1], yaw, v, w)

    def _image(self, i: int, frame: _Frame, role: str, want_image: Callable[[int], bool] | None) -> ImageMsg | BadMsg:
        if frame.data_path is None or frame.image_cause:
            return BadMsg(role, i, frame.t_ns, f"frame {i}: {frame.image_cause}")
        if want_image is not None and not want_image(i):
            return ImageMsg(i, frame.t_ns, frame.t_ns, "compressed", "")
        try:
            data = (self._blobs / frame.data_path).read_bytes()
        except OSError as exc:
            return BadMsg(role, i, frame.t_ns, f"frame {i}: {frame.data_path} cannot be read ({type(exc).__name__})")
        return ImageMsg(i, frame.t_ns, frame.t_ns, "compressed", still_encoding(data), data)

    def release_calibration(self) -> dict | None:
        """CAM_F0 of the first frame that carries it, sized by the first readable JPEG (None: no
        frame carries a CAM_F0 calibration; CalibrationError: one does but it does not convert)."""
        cam = next(
            (
                f["cams"][IMAGE_TOPIC]
                for f in self._raw
                if isinstance(f.get("cams"), dict)
                and isinstance(f["cams"].get(IMAGE_TOPIC), dict)
                and "cam_intrinsic" in f["cams"][IMAGE_TOPIC]
            ),
            None,
        )
        if cam is None:
            return None
        where = f"{self.source}: cams['{IMAGE_TOPIC}']"
        try:
            k = _floats(cam["cam_intrinsic"], 9).reshape(3, 3)
            d = _floats(cam["distortion"], 5)
            mount = mount_from_extrinsic(
                _floats(cam["sensor2lidar_rotation"], 9), _floats(cam["sensor2lidar_translation"], 3)
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise CalibrationError(f"{where} does not convert ({type(exc).__name__}: {exc})") from exc
        size = self._image_size()
        if size is None:
            raise CalibrationError(f"{where}: no readable {IMAGE_TOPIC} JPEG to take the image size from")
        try:
            camera = PinholeRadtan(*size, k[0, 0], k[1, 1], k[0, 2], k[1, 2], *(float(c) for c in d))
        except ValueError as exc:
            raise CalibrationError(f"{where}: {exc}") from exc
        return {"camera": camera.to_dict(), "mount": mount.to_dict()}

    def _image_size(self) -> tuple[int, int] | None:
        """(width, height) from the first CAM_F0 JPEG whose header reads."""
        for frame in self._frames:
            if frame.data_path is None:
                continue
            try:
                height, width, _, _ = simplejpeg.decode_jpeg_header((self._blobs / frame.data_path).read_bytes())
            except (OSError, ValueError):
                continue
            return int(width), int(height)
        return None


READER = NavsimLog
