"""Camera models against OpenCV, inverse round trips, serialisation, dual fisheye halves, mounts."""

import json
import math

import cv2
import numpy as np
import pytest

from fleetdata.pipeline.video.camera import (
    CameraMount,
    DualFisheye,
    OpenCVFisheye,
    PinholeRadtan,
    camera_from_dict,
)

FISHEYE = OpenCVFisheye(1920, 1080, 561.3, 559.8, 961.2, 538.4, 0.021, -0.0062, 0.0013, -0.00021)
PINHOLE = PinholeRadtan(640, 480, 502.1, 499.7, 321.4, 238.6, -0.28, 0.071, 0.0006, -0.0004, 0.011)
LENS = OpenCVFisheye(640, 640, 190.0, 190.5, 319.2, 320.4, 0.03, -0.01, 0.002, 0.0, math.radians(97))
DUAL = DualFisheye(
    1280, 640, LENS, OpenCVFisheye(640, 640, 191.0, 190.2, 320.6, 318.9, 0.028, -0.009, 0.0015, 0.0, math.radians(97))
)


def _directions(rng: np.random.Generator, n: int, max_theta_rad: float) -> np.ndarray:
    """Random unit vectors up to max_theta_rad off the optical axis, uniform over that cap."""
    cos_theta = rng.uniform(math.cos(max_theta_rad), 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    sin_theta = np.sqrt(1 - cos_theta**2)
    return np.stack([sin_theta * np.cos(phi), sin_theta * np.sin(phi), cos_theta], axis=1)


def _angle_rad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between rows, accurate for tiny angles."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return 2 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=1) / 2, 0, 1))


def test_fisheye_project_matches_opencv():
    rng = np.random.default_rng(0)
    points = _directions(rng, 5000, math.radians(89)) * rng.uniform(0.2, 50.0, (5000, 1))
    uv, valid = FISHEYE.project(points)
    ref, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), FISHEYE.K, FISHEYE.D)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6, rtol=0)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < 1919.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 1079.5)
    np.testing.assert_array_equal(valid, inside)


def test_fisheye_beyond_90_degrees_follows_the_equidistant_formula():
    theta = np.radians([91.0, 120.0, 170.0])
    points = np.stack([np.sin(theta), np.zeros(3), np.cos(theta)], axis=1) * 3.0
    wide = OpenCVFisheye(4000, 4000, 300.0, 300.0, 1999.5, 1999.5, 0.01, -0.001, 0.0, 0.0)
    uv, valid = wide.project(points)
    theta_d = theta * (1 + 0.01 * theta**2 - 0.001 * theta**4)
    np.testing.assert_allclose(uv[:, 0], 300.0 * theta_d + 1999.5, atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], 1999.5, atol=1e-9)
    assert valid.all()


def test_fisheye_unproject_inverts_project_to_95_degrees():
    rng = np.random.default_rng(1)
    rays = _directions(rng, 20000, math.radians(95))
    big = OpenCVFisheye(6000, 6000, FISHEYE.fx, FISHEYE.fy, 2999.5, 3001.0, *FISHEYE.D)
    uv, valid = big.project(rays * rng.uniform(0.1, 100.0, (20000, 1)))
    back, back_valid = big.unproject(uv)
    assert valid.all() and back_valid.all()
    assert _angle_rad(back, rays).max() < 1e-9
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-12)


def test_fisheye_every_pixel_round_trips():
    cam = FISHEYE.scaled(0.25)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
    rays, valid = cam.unproject(uv)
    assert valid.all()
    uv2, valid2 = cam.project(rays)
    assert valid2.all()
    assert np.abs(uv2 - uv).max() < 1e-9


def test_fisheye_field_of_view_limits_validity():
    lens = OpenCVFisheye(2000, 2000, 300.0, 300.0, 999.5, 999.5, max_theta_rad=math.radians(80))
    uv, valid = lens.project(
        np.array(
            [
                [math.sin(math.radians(79)), 0, math.cos(math.radians(79))],
                [math.sin(math.radians(81)), 0, math.cos(math.radians(81))],
            ]
        )
    )
    assert valid.tolist() == [True, False]
    rays, ok = lens.unproject(np.array([[999.5 + 300 * math.radians(81), 999.5]]))
    assert not ok[0]
    with pytest.raises(ValueError):
        OpenCVFisheye(100, 100, 50.0, 50.0, 49.5, 49.5, k1=-0.2, max_theta_rad=math.radians(150))


def test_pinhole_project_matches_opencv():
    rng = np.random.default_rng(2)
    points = _directions(rng, 5000, math.radians(40)) * rng.uniform(0.2, 50.0, (5000, 1))
    uv, valid = PINHOLE.project(points)
    assert (np.sum(points[:, :2] ** 2, axis=1) / points[:, 2] ** 2 < PINHOLE.r2_max).all()
    ref, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), PINHOLE.K, PINHOLE.D)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6, rtol=0)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < 639.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 479.5)
    np.testing.assert_array_equal(valid, inside)


def test_pinhole_unproject_matches_opencv_undistort_points():
    v, u = np.mgrid[0:480:7, 0:640:7]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    rays, valid = PINHOLE.unproject(uv)
    assert valid.all()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), PINHOLE.K, PINHOLE.D, criteria=criteria).reshape(-1, 2)
    np.testing.assert_allclose(rays[:, :2] / rays[:, 2:], ref, atol=1e-9, rtol=0)


def test_pinhole_round_trip_and_rejections():
    rng = np.random.default_rng(3)
    rays = _directions(rng, 5000, math.radians(35))
    uv, valid = PINHOLE.project(rays * 4.0)
    back, ok = PINHOLE.unproject(uv[valid])
    assert ok.all()
    assert _angle_rad(back, rays[valid]).max() < 1e-9
    # Far off-axis, strong barrel distortion folds back into the image: such points are invalid.
    barrel = PinholeRadtan(640, 480, 300.0, 300.0, 319.5, 239.5, k1=-0.3)
    folded = np.array([[math.sqrt(3.0), 0.0, 1.0]])  # r^2 = 3 > r2_max = 1 / 0.9
    uv_folded, ok_folded = barrel.project(folded)
    assert abs(uv_folded[0, 0] - 319.5) < 100 and not ok_folded[0]
    assert PINHOLE.project(np.array([[0.1, 0.1, -1.0]]))[1].tolist() == [False]
    assert FISHEYE.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]))[1].tolist() == [False, False]


@pytest.mark.parametrize("camera", [FISHEYE, PINHOLE, DUAL, OpenCVFisheye(64, 48, 30, 30, 31.5, 23.5)])
def test_to_dict_round_trips_exactly_through_json(camera):
    d = json.loads(json.dumps(camera.to_dict()))
    assert d["model"] in ("opencv_fisheye", "pinhole_radtan", "dual_fisheye")
    again = camera_from_dict(d)
    assert again == camera and type(again) is type(camera)
    assert type(camera).from_dict(d) == camera
    with pytest.raises(ValueError):
        camera_from_dict({**d, "model": "kannala_brandt"})


def test_mount_to_dict_round_trips():
    mount = CameraMount(0.31, -0.02, 0.57, 0.011, 0.29, -0.013)
    assert CameraMount.from_dict(json.loads(json.dumps(mount.to_dict()))) == mount


@pytest.mark.parametrize("camera", [FISHEYE, PINHOLE, DUAL])
def test_scaled_matches_a_resized_image(camera):
    rng = np.random.default_rng(4)
    points = _directions(rng, 2000, math.radians(35)) * 5.0
    small = camera.scaled(0.5)
    assert (small.width, small.height) == (camera.width // 2, camera.height // 2)
    uv, valid = camera.project(points)
    uv_small, _ = small.project(points)
    np.testing.assert_allclose(uv_small[valid], (uv[valid] + 0.5) * 0.5 - 0.5, atol=1e-9)
    np.testing.assert_allclose(FISHEYE.scaled(0.25).K[:2, :2], FISHEYE.K[:2, :2] / 4)


def test_dual_fisheye_halves():
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [1.0, 0.2, 0.05], [1.0, 0.2, -0.05]])
    uv, valid = DUAL.project(points)
    assert valid.all()
    np.testing.assert_allclose(uv[0], (LENS.cx, LENS.cy))
    np.testing.assert_allclose(uv[1], (640 + DUAL.back.cx, DUAL.back.cy))
    assert uv[2, 0] < 640 <= uv[3, 0]  # just in front: front lens (left); just behind: back lens (right)
    # The back lens looks backward: a point to the camera's right (+x) appears on the back image's left.
    right_behind, _ = DUAL.project(np.array([[0.5, 0.0, -1.0]]))
    assert right_behind[0, 0] < 640 + DUAL.back.cx
    with pytest.raises(ValueError):
        DualFisheye(1280, 640, LENS, OpenCVFisheye(600, 640, 190.0, 190.0, 300.0, 320.0))


def test_dual_fisheye_every_pixel_round_trips():
    cam = DUAL.scaled(0.25)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
    rays, valid = cam.unproject(uv)
    in_back = uv[:, 0] >= cam.width // 2
    assert valid.any() and not valid.all()  # the image circles leave black corners
    assert (rays[valid & ~in_back, 2] > -0.2).all() and (rays[valid & in_back, 2] < 0.2).all()
    uv2, valid2 = cam.project(rays[valid])
    assert valid2.all()
    # Overlap pixels (beyond 90 degrees) re-project through the nearer lens to the same ray.
    again, _ = cam.unproject(uv2)
    assert _angle_rad(again, rays[valid]).max() < 1e-6
    own = (rays[valid, 2] >= 0) != in_back[valid]
    assert np.abs(uv2[own] - uv[valid][own]).max() < 1e-9


def test_mount_pitched_down_90_degrees_looks_at_the_ground():
    mount = CameraMount(0.2, 0.0, 1.0, 0.0, math.pi / 2, 0.0)
    T = mount.T_base_optical()
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, 2], (0, 0, -1), atol=1e-12)  # optical axis points down
    # The image centre sees the ground point right below the lens; image "up" (-y) is forward.
    centre = T @ np.array([0.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(centre[:3], (0.2, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ (0, -1, 0), (1, 0, 0), atol=1e-12)


def test_mount_axes_and_angle_signs():
    level = CameraMount(0.3, 0.1, 0.5).T_base_optical()
    np.testing.assert_allclose(level[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(level[:3, 3], (0.3, 0.1, 0.5))
    assert CameraMount(0, 0, 0.5, pitch_rad=0.3).T_base_optical()[2, 2] == pytest.approx(-math.sin(0.3))
    assert CameraMount(0, 0, 0.5, yaw_rad=0.3).T_base_optical()[1, 2] == pytest.approx(math.sin(0.3))
    # Positive roll lifts the camera's left side: optical x (right) gains a downward component.
    assert CameraMount(0, 0, 0.5, roll_rad=0.2).T_base_optical()[2, 0] == pytest.approx(-math.sin(0.2))
