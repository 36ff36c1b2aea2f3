"""Calibration loaders: every format round-trips to the same camera model; bad files name file and key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from fleetdata.pipeline.sample_data.generate import instance_calibration
from fleetdata.pipeline.video.calibration import CalibrationError, load_calibration
from fleetdata.pipeline.video.camera import CameraMount, OpenCVFisheye, PinholeRadtan, camera_from_dict

FISHEYE = OpenCVFisheye(1920, 1080, 557.3, 556.9, 961.2, 538.4, 0.021, -0.0104, 0.0019, -0.00051)
PINHOLE = PinholeRadtan(640, 480, 525.1, 524.7, 322.5, 238.9, -0.081, 0.021, 0.00031, -0.00042, 0.0013)


def _write(path: Path, data, fmt: str) -> Path:
    path.write_text(json.dumps(data) if fmt == "json" else yaml.safe_dump(data, sort_keys=False))
    return path


def camera_info_yaml(cam: OpenCVFisheye | PinholeRadtan) -> dict:
    """As ROS camera_calibration writes ost.yaml."""
    model = "equidistant" if isinstance(cam, OpenCVFisheye) else "plumb_bob"
    return {
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_name": "front",
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in cam.K.ravel()]},
        "distortion_model": model,
        "distortion_coefficients": {"rows": 1, "cols": len(cam.D), "data": [float(v) for v in cam.D]},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0]},
    }


def camera_info_msg_yaml(cam: PinholeRadtan) -> dict:
    """A ROS2 sensor_msgs/CameraInfo dumped to YAML (lower-case fields)."""
    return {
        "header": {"frame_id": "camera"},
        "height": cam.height,
        "width": cam.width,
        "distortion_model": "plumb_bob",
        "d": [float(v) for v in cam.D],
        "k": [float(v) for v in cam.K.ravel()],
        "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
        "p": [0.0] * 12,
        "binning_x": 0,
        "binning_y": 0,
    }


def kalibr_yaml(cam: OpenCVFisheye | PinholeRadtan) -> dict:
    fisheye = isinstance(cam, OpenCVFisheye)
    coeffs = list(cam.D) if fisheye else [cam.k1, cam.k2, cam.p1, cam.p2]
    return {
        "cam0": {
            "cam_overlaps": [],
            "camera_model": "pinhole",
            "distortion_coeffs": [float(v) for v in coeffs],
            "distortion_model": "equidistant" if fisheye else "radtan",
            "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy],
            "resolution": [cam.width, cam.height],
            "rostopic": "/camera/image_raw",
            "T_cam_imu": [[1.0, 0, 0, 0.1], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
        }
    }


def lens_profile_json(cam: OpenCVFisheye) -> dict:
    """As Gyroflow's lens calibrator writes a profile (distortion_model null = opencv_fisheye)."""
    return {
        "name": "fleet front",
        "calibrated_by": "test",
        "camera_brand": "Acme",
        "camera_model": "F1",
        "lens_model": "fisheye",
        "calib_dimension": {"w": cam.width, "h": cam.height},
        "orig_dimension": {"w": cam.width, "h": cam.height},
        "output_dimension": {"w": cam.width, "h": cam.height},
        "input_horizontal_stretch": 1.0,
        "input_vertical_stretch": 1.0,
        "num_images": 12,
        "fps": 20.0,
        "official": False,
        "asymmetrical": False,
        "fisheye_params": {
            "RMS_error": 0.31,
            "camera_matrix": cam.K.tolist(),
            "distortion_coeffs": [float(v) for v in cam.D],
            "radial_distortion_limit": None,
        },
        "calibrator_version": "1.5.0",
        "date": "2026-01-01",
        "distortion_model": None,
    }


@pytest.mark.parametrize(
    "robot,dataset", [("fleet-017", "fleet"), ("jackal-01", "scand_jackal"), ("sacson-01", "sacson")]
)
def test_fleetdata_json_round_trips_every_model_with_mount(tmp_path: Path, robot: str, dataset: str):
    cal = instance_calibration(3, dataset, robot, 1.0, (1920, 1080))
    loaded = load_calibration(_write(tmp_path / f"{robot}.json", cal, "json"))
    assert loaded.format == "fleetdata_json"
    assert loaded.camera == camera_from_dict(cal["camera"])
    assert loaded.mount == CameraMount.from_dict(cal["mount"])
    assert loaded.camera.to_dict() == cal["camera"]


@pytest.mark.parametrize("cam", [FISHEYE, PINHOLE], ids=["equidistant", "plumb_bob"])
def test_camera_info_yaml_round_trips(tmp_path: Path, cam):
    loaded = load_calibration(_write(tmp_path / "ost.yaml", camera_info_yaml(cam), "yaml"))
    assert (loaded.camera, loaded.mount, loaded.format) == (cam, None, "camera_info_yaml")


def test_dumped_camera_info_message_round_trips(tmp_path: Path):
    loaded = load_calibration(_write(tmp_path / "camera_info.yml", camera_info_msg_yaml(PINHOLE), "yaml"))
    assert loaded.camera == PINHOLE


@pytest.mark.parametrize(
    "cam",
    [FISHEYE, PinholeRadtan(640, 480, 525.1, 524.7, 322.5, 238.9, -0.081, 0.021, 0.00031, -0.00042)],
    ids=["equidistant", "radtan"],
)
def test_kalibr_camchain_round_trips(tmp_path: Path, cam):
    loaded = load_calibration(_write(tmp_path / "camchain.yaml", kalibr_yaml(cam), "yaml"))
    assert (loaded.camera, loaded.mount, loaded.format) == (cam, None, "kalibr_yaml")


def test_lens_profile_json_round_trips(tmp_path: Path):
    loaded = load_calibration(_write(tmp_path / "lens.json", lens_profile_json(FISHEYE), "json"))
    assert (loaded.camera, loaded.mount, loaded.format) == (FISHEYE, None, "lens_profile_json")


def test_equal_geometry_has_equal_hash_whatever_the_format(tmp_path: Path):
    a = load_calibration(_write(tmp_path / "a.yaml", camera_info_yaml(FISHEYE), "yaml"))
    b = load_calibration(_write(tmp_path / "b.json", lens_profile_json(FISHEYE), "json"))
    c = load_calibration(_write(tmp_path / "c.json", {"camera": FISHEYE.to_dict()}, "json"))
    assert a.calibration_hash == b.calibration_hash == c.calibration_hash
    d = load_calibration(
        _write(tmp_path / "d.json", {"camera": FISHEYE.to_dict(), "mount": CameraMount(0.3, 0, 0.5).to_dict()}, "json")
    )
    assert d.calibration_hash != a.calibration_hash


def _drop(d: dict, dotted: str) -> dict:
    d = json.loads(json.dumps(d))
    *parents, leaf = dotted.split(".")
    target = d
    for p in parents:
        target = target[p]
    del target[leaf]
    return d


@pytest.mark.parametrize(
    "name,data,fmt,missing",
    [
        ("ost.yaml", _drop(camera_info_yaml(PINHOLE), "camera_matrix.data"), "yaml", "camera_matrix.data"),
        ("ost.yaml", _drop(camera_info_yaml(PINHOLE), "image_height"), "yaml", "image_height"),
        ("ost.yaml", _drop(camera_info_yaml(PINHOLE), "distortion_model"), "yaml", "distortion_model"),
        ("camchain.yaml", _drop(kalibr_yaml(PINHOLE), "cam0.resolution"), "yaml", "cam0.resolution"),
        ("camchain.yaml", _drop(kalibr_yaml(PINHOLE), "cam0.distortion_coeffs"), "yaml", "cam0.distortion_coeffs"),
        (
            "lens.json",
            _drop(lens_profile_json(FISHEYE), "fisheye_params.distortion_coeffs"),
            "json",
            "fisheye_params.distortion_coeffs",
        ),
        ("lens.json", _drop(lens_profile_json(FISHEYE), "calib_dimension.h"), "json", "calib_dimension.h"),
        ("robot.json", _drop({"camera": FISHEYE.to_dict()}, "camera.fx"), "json", "camera.fx"),
        ("robot.json", {"camera": FISHEYE.to_dict(), "mount": {"x_m": 0.1}}, "json", "mount.y_m"),
    ],
)
def test_missing_key_error_names_file_and_key(tmp_path: Path, name: str, data: dict, fmt: str, missing: str):
    path = _write(tmp_path / name, data, fmt)
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    assert str(path) in str(err.value) and repr(missing) in str(err.value)


@pytest.mark.parametrize(
    "name,text,expect",
    [
        (
            "ost.yaml",
            yaml.safe_dump({**camera_info_yaml(PINHOLE), "distortion_model": "fov"}),
            "unsupported distortion",
        ),
        ("camchain.yaml", yaml.safe_dump({"cam0": {**kalibr_yaml(PINHOLE)["cam0"], "camera_model": "omni"}}), "omni"),
        ("lens.json", json.dumps({**lens_profile_json(FISHEYE), "distortion_model": "poly3"}), "poly3"),
        ("lens.json", json.dumps({**lens_profile_json(FISHEYE), "input_horizontal_stretch": 1.33}), "anamorphic"),
        ("robot.json", json.dumps({"camera": {**FISHEYE.to_dict(), "fx": -1.0}}), "focal lengths must be positive"),
        ("robot.json", "{not json", "cannot read as JSON"),
        ("notes.json", json.dumps({"hello": 1}), "unrecognised calibration JSON"),
        ("calib.txt", "fx=1", "unknown calibration file type"),
    ],
)
def test_bad_files_raise_calibration_error_naming_the_file(tmp_path: Path, name: str, text: str, expect: str):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CalibrationError, match=expect) as err:
        load_calibration(path)
    assert str(path) in str(err.value)


def test_missing_file(tmp_path: Path):
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(tmp_path / "nope.json")
