"""Sample CODa sequences in the release's own file layout (what ``pipeline/logs/releases/coda.py``
and the coda-devkit read; see that module for the layout).

Under ``OUT/coda/``, per sequence ``<seq>`` (``0`` and ``1``):

- ``timestamps/<seq>.txt``: the frame times, ``"%10.6f"`` Unix seconds (the camera stamps of the
  truth rounded to the microsecond, the precision of the release; frames are rendered and poses
  written at exactly those times);
- ``2d_rect/cam0/<seq>/2d_rect_cam0_<seq>_<frame>.jpg``: the rectified left camera, rendered
  through the true rectified pinhole (the intrinsics of ``P``) at the true mount;
- ``poses/dense/<seq>.txt``: ``ts x y z qw qx qy qz`` per frame (ts 6 decimals, the rest 8, as in
  DATA_REPORT.md's example), the os1 lidar in LeGO-LOAM's map frame (its first pose at the
  origin). Sequence ``1`` also has ``poses/dense_global/1.txt`` in a shared map frame (a fixed
  yaw and offset away) and, like the real LeGO-LOAM output, its ``dense`` file drifts (a heading
  error growing 0.4 deg/s about the first pose): the reader must prefer ``dense_global``;
- ``calibrations/<seq>/``: the seven files of DATA_REPORT.md in their schema (camera_info YAML
  for the intrinsics, ``extrinsic_matrix`` blocks; ``calib_os1_to_cam{0,1}.yaml`` also hold the
  ``projection_matrix`` lidar -> rectified image that ``scripts/gen_calibrations.py`` adds). The
  numbers follow DATA_REPORT.md's examples (1224x1024 intrinsics scaled to the sample width, its
  rectification matrix and cam0-to-cam1 baseline); the os1 sits on the base at (0.08, 0, 0.92) m,
  level (an assumption: the report prints no ``calib_os1_to_base`` example).

The true camera is the rectified cam0 (a distortion-free pinhole) mounted 9 deg down (the tilt of
DATA_REPORT.md's os1-to-cam0 example); ``calib_os1_to_cam0.yaml`` is derived from that mount, the
lidar's pose and the rectification so the devkit's chain ``P @ R @ T_os1_to_cam0 @ p_os1`` lands
on the rendered pixels.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from fleetdata.pipeline.sample_data.jobs import LogJob, SampleDataConfig, log_seconds
from fleetdata.pipeline.sample_data.logs import LogSpec, LogTruth, SensorSpec
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.writers import Topics
from fleetdata.pipeline.video.camera import CameraMount, PinholeRadtan

FOLDER = "coda"
ROBOT = "coda-husky"
SEQUENCES = ("0", "1")
RATE_HZ = 10.0
# DATA_REPORT.md: sequence 0 starts at 1673884185.589118 (2023-01-16); sequence 1 an hour later.
T0_NS = 1_673_884_185_589_118_000
FULL_W, FULL_H = 1224, 1024
# DATA_REPORT.md's calib_cam0_intrinsics.yaml example (full resolution).
K_FULL = (730.271578753826, 729.707285068689, 610.90462936767, 537.715474717007)
D_RAW = (-0.0559502131995934, 0.123761456061624, 0.00114530935813615, -0.00367111451580028, -0.0636070725936968)
P_FULL = (730.93414758424547, 606.62505340576172, 531.60715866088867)  # f, cx, cy
R_RECT = (
    (0.99977534231419884, -0.015206958507487951, 0.014765273904612077),
    (0.015024146363298435, 0.99981006328490463, 0.012414200751121740),
    (-0.014951251672715080, -0.012189576169272843, 0.99981391984020351),
)
BASELINE_M = 0.197673440251558  # |T| of DATA_REPORT.md's calib_cam0_to_cam1 example
OS1_ON_BASE = (0.08, 0.0, 0.92)
MOUNT = CameraMount(0.10, 0.10, 0.87, 0.0, math.radians(8.96), -0.005)  # the rectified cam0
GLOBAL_FROM_MAP = (1.2, 35.0, -12.0, 0.3)  # dense_global frame: yaw rad, x, y, z of the map origin
DRIFT_RADPS = math.radians(0.4)


def _rotation(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def _homogeneous(R: np.ndarray, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _camera(scale: float) -> PinholeRadtan:
    f, cx, cy = P_FULL
    return PinholeRadtan(FULL_W, FULL_H, f, f, cx, cy).scaled(scale)


def _frames() -> dict[str, np.ndarray]:
    """The sequence's transforms: T_base_os1, T_rect_cam0 (R), T_cam0_os1, T_cam1_cam0, T_vnav_os1."""
    T_base_os1 = _homogeneous(np.eye(3), OS1_ON_BASE)
    T_rect_cam0 = _homogeneous(_rotation(np.array(R_RECT)))
    # rect = R @ cam0, so cam0 -> base is T_base_rect @ R; os1 -> cam0 = (T_base_rect @ R)^-1 @ T_base_os1.
    T_cam0_os1 = np.linalg.inv(MOUNT.T_base_optical() @ T_rect_cam0) @ T_base_os1
    R_cam1 = _rotation(
        np.array(
            [
                [0.999607939093204, -0.00728019495660303, 0.0270363988583955],
                [0.00661202516157305, 0.999672512844786, 0.024721411485882],
                [-0.0272075214802657, -0.0245329538373475, 0.999328717165135],
            ]
        )
    )
    T_cam1_cam0 = _homogeneous(R_cam1, (-0.197673440251558, 0.00128769601558891, 0.00253652872125049))
    T_vnav_os1 = _homogeneous(_rz(math.pi / 2), (0.0, 0.0, -0.35))
    return {
        "base_os1": T_base_os1,
        "rect_cam0": T_rect_cam0,
        "cam0_os1": T_cam0_os1,
        "cam1_cam0": T_cam1_cam0,
        "vnav_os1": T_vnav_os1,
    }


def _sequence_files(seq: str) -> tuple[str, ...]:
    files = [f"{FOLDER}/2d_rect/cam0/{seq}", f"{FOLDER}/poses/dense/{seq}.txt", f"{FOLDER}/calibrations/{seq}"]
    if seq == "1":
        files.append(f"{FOLDER}/poses/dense_global/{seq}.txt")
    return tuple(files)


def plan_jobs(cfg: SampleDataConfig) -> list[LogJob]:
    """One job per sequence, both of the same Husky (one camera, one calibration)."""
    camera = _camera(cfg.width / 1920)
    calibration = {
        "robot_instance": ROBOT,
        "dataset": "coda",
        "camera": camera.to_dict(),
        "mount": MOUNT.to_dict(),
    }
    jobs = []
    for k, seq in enumerate(SEQUENCES):
        spec = LogSpec(
            name=f"coda_{seq}",
            dataset="coda",
            embodiment="clearpath_husky",
            robot_instance=ROBOT,
            duration_s=log_seconds(cfg),
            t0_ns=T0_NS + k * 3_600_000_000_000,
            # The os1 triggers the cameras: a steady 10 Hz with little jitter, no drops.
            camera=SensorSpec("cam0", RATE_HZ, stamp_jitter_ms=0.3, latency_ms=0.0, latency_jitter_ms=0.0),
            odom=SensorSpec("poses", RATE_HZ, stamp_jitter_ms=0.0, latency_ms=0.0, latency_jitter_ms=0.0),
            seed=(cfg.seed, 7, k),
        )
        jobs.append(
            LogJob(
                spec,
                "coda",
                f"{FOLDER}/timestamps/{seq}.txt",
                Topics("cam0", "poses"),
                calibration,
                _sequence_files(seq),
            )
        )
    return jobs


def seconds_text(t_us: int) -> str:
    """Microseconds as the release writes seconds (``"%10.6f"``), exactly."""
    return f"{t_us // 1_000_000}.{t_us % 1_000_000:06d}"


def _quaternion_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix, w >= 0."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return w, x, y, z


def pose_row(t_us: int, T_map_os1: np.ndarray) -> str:
    """One pose-file line: ``ts x y z qw qx qy qz``."""
    values = (*T_map_os1[:3, 3], *_quaternion_wxyz(T_map_os1[:3, :3]))
    return " ".join([seconds_text(t_us), *(f"{v:.8f}" for v in values)]) + "\n"


def _block(M: np.ndarray, indent: str = "  ") -> str:
    data = ", ".join(repr(float(v)) for v in M.reshape(-1))
    return f"{indent}rows: {M.shape[0]}\n{indent}cols: {M.shape[1]}\n{indent}data: [{data}]\n"


def _intrinsics_yaml(name: str, camera: PinholeRadtan, scale: float, R: np.ndarray, P: np.ndarray) -> str:
    fx, fy, cx, cy = K_FULL
    sx, sy = camera.width / FULL_W, camera.height / FULL_H
    K = np.array([[fx * sx, 0.0, (cx + 0.5) * sx - 0.5], [0.0, fy * sy, (cy + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
    return (
        f"image_width: {camera.width}\nimage_height: {camera.height}\ncamera_name: {name}\n"
        f"camera_matrix:\n{_block(K)}distortion_model: plumb_bob\n"
        f"distortion_coefficients:\n{_block(np.array([D_RAW]))}"
        f"rectification_matrix:\n{_block(R)}projection_matrix:\n{_block(P)}"
    )


def _extrinsic_yaml(T: np.ndarray, projection: np.ndarray | None = None) -> str:
    text = f"extrinsic_matrix:\n{_block(T)}"
    return text if projection is None else text + f"projection_matrix:\n{_block(projection)}"


def calibration_files(camera: PinholeRadtan, scale: float) -> dict[str, str]:
    """The seven files of ``calibrations/<seq>/`` (name -> text)."""
    fr = _frames()
    P0 = np.array([[camera.fx, 0.0, camera.cx, 0.0], [0.0, camera.fy, camera.cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P1 = P0.copy()
    P1[0, 3] = -camera.fx * BASELINE_M
    R0 = fr["rect_cam0"][:3, :3]
    # The rectified pair shares one orientation: rect = R1 @ cam0 = R2 @ cam1.
    R1 = R0 @ fr["cam1_cam0"][:3, :3].T
    T_cam1_os1 = fr["cam1_cam0"] @ fr["cam0_os1"]
    to_rect = lambda R, T, P: P @ _homogeneous(R) @ T  # noqa: E731 - gen_calibrations.compute_lidar_to_rect
    cam0_cam1 = fr["cam1_cam0"]
    cam0_to_cam1 = (
        "extrinsic_matrix:\n  R:\n"
        + _block(cam0_cam1[:3, :3], "    ")
        + "  T: ["
        + ", ".join(repr(float(v)) for v in cam0_cam1[:3, 3])
        + "]\n"
    )
    return {
        "calib_cam0_intrinsics.yaml": _intrinsics_yaml("narrow_stereo/left", camera, scale, R0, P0),
        "calib_cam0_to_cam1.yaml": cam0_to_cam1,
        "calib_cam1_intrinsics.yaml": _intrinsics_yaml("narrow_stereo/right", camera, scale, R1, P1),
        "calib_os1_to_base.yaml": _extrinsic_yaml(fr["base_os1"]),
        "calib_os1_to_cam0.yaml": _extrinsic_yaml(fr["cam0_os1"], to_rect(R0, fr["cam0_os1"], P0)),
        "calib_os1_to_cam1.yaml": _extrinsic_yaml(T_cam1_os1, to_rect(R1, T_cam1_os1, P1)),
        "calib_os1_to_vnav.yaml": _extrinsic_yaml(fr["vnav_os1"]),
    }


def _write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _replace_dir(tmp: Path, path: Path) -> None:
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)


def write_log(
    out: Path,
    job: LogJob,
    truth: LogTruth,
    renderer: Renderer,
    jpeg_quality: int,
    on_frame: Callable[[], None] | None = None,
) -> dict[str, int]:
    """One sequence: images, poses and calibration first, the timestamp file (its identity) last."""
    root, seq = out / FOLDER, Path(job.path).stem
    fr = _frames()
    T_base_os1 = fr["base_os1"]
    T_os1_base = np.linalg.inv(T_base_os1)
    camera = renderer.camera
    t_us = [int(round(t / 1000)) for t in truth.camera.stamp_ns.tolist()]
    t_us = [t for t in t_us if truth.poses.t0_ns <= t * 1000 <= truth.poses.t_end_ns]

    image_dir = root / "2d_rect" / "cam0" / seq
    tmp_dir = image_dir.with_name(f".{seq}.tmp")
    shutil.rmtree(tmp_dir, ignore_errors=True)
    tmp_dir.mkdir(parents=True)
    dense, dense_global = [], []
    yaw_g, gx, gy, gz = GLOBAL_FROM_MAP
    T_global_map = _homogeneous(_rz(yaw_g), (gx, gy, gz))
    for frame, t in enumerate(t_us):
        x, y, yaw = (float(v) for v in truth.poses.at(t * 1000))
        image = renderer.render(x, y, yaw, (t * 1000 - truth.spec.t0_ns) * 1e-9)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        (tmp_dir / f"2d_rect_cam0_{seq}_{frame}.jpg").write_bytes(jpeg.tobytes())
        # The odom frame is the base's first pose; the map frame is the os1's first pose.
        T_map_os1 = T_os1_base @ _homogeneous(_rz(yaw), (x, y, 0.0)) @ T_base_os1
        if seq == "1":
            dense_global.append(pose_row(t, T_global_map @ T_map_os1))
            drift = _homogeneous(_rz(DRIFT_RADPS * (t - t_us[0]) * 1e-6))
            T_map_os1 = drift @ T_map_os1
        dense.append(pose_row(t, T_map_os1))
        if on_frame:
            on_frame()
    _replace_dir(tmp_dir, image_dir)
    _write_text(root / "poses" / "dense" / f"{seq}.txt", "".join(dense))
    if dense_global:
        _write_text(root / "poses" / "dense_global" / f"{seq}.txt", "".join(dense_global))
    calib_dir = root / "calibrations" / seq
    tmp_calib = calib_dir.with_name(f".{seq}.tmp")
    shutil.rmtree(tmp_calib, ignore_errors=True)
    tmp_calib.mkdir(parents=True)
    assert isinstance(camera, PinholeRadtan)  # CODa's camera (_camera)
    for name, text in calibration_files(camera, camera.width / FULL_W).items():
        (tmp_calib / name).write_text(text, encoding="utf-8")
    _replace_dir(tmp_calib, calib_dir)
    _write_text(root / "timestamps" / f"{seq}.txt", "".join(f"{seconds_text(t)}\n" for t in t_us))
    return {"cam0": len(t_us), "poses": len(t_us)}
