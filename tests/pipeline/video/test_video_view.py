"""Target views, remap plans and their cache, colour conversion: the small contracts."""

from __future__ import annotations

import math
from dataclasses import replace

import av
import cv2
import numpy as np
import pytest

from fleetdata.pipeline.video.calibration import Calibration, CalibrationError
from fleetdata.pipeline.video.camera import CameraMount, DualFisheye, OpenCVFisheye, PinholeRadtan
from fleetdata.pipeline.video.undistort import MapCache, build_plan, camera_for_frame, yuv_to_bgr_matrix
from fleetdata.pipeline.video.view import TargetView, default_view, native_hfov_deg

FISHEYE = OpenCVFisheye(640, 360, 186.0, 186.0, 319.5, 179.5, 0.02, -0.01, 0.002, -0.0005)
PINHOLE = PinholeRadtan(640, 480, 525.0, 525.0, 319.5, 239.5, -0.08, 0.02)
LENS = OpenCVFisheye(320, 320, 95.5, 95.5, 159.5, 159.5, 0.01)
DUAL = DualFisheye(640, 320, LENS, LENS)
MOUNT = CameraMount(0.3, 0.0, 0.55, roll_rad=0.02, pitch_rad=0.3, yaw_rad=0.01)


def test_view_id_is_a_stable_hash_of_the_definition():
    v = TargetView(hfov_deg=120.0)
    assert v.view_id == TargetView(hfov_deg=120.0, pitch_down_deg=15.0, width_px=352, height_px=128).view_id
    assert len(v.view_id) == 16
    others = {
        replace(v, hfov_deg=110.0).view_id,
        replace(v, pitch_down_deg=10.0).view_id,
        replace(v, width_px=320).view_id,
        replace(v, height_px=96).view_id,
    }
    assert v.view_id not in others and len(others) == 4


def test_view_is_a_level_pinhole_at_the_lens_pitched_down():
    v = TargetView(hfov_deg=90.0, pitch_down_deg=15.0)
    assert v.focal_px == pytest.approx(176.0)
    # A point level with the lens, straight ahead, sits 15 degrees above the image centre, mid-row:
    # whatever the physical mount's pitch, roll and yaw.
    uv, ok = v.project_base_points(np.array([[10.3, 0.0, 0.55]]), MOUNT)
    assert (
        ok[0]
        and uv[0, 0] == pytest.approx(175.5)
        and uv[0, 1] == pytest.approx(63.5 - 176 * math.tan(math.radians(15)))
    )
    # Points behind the lens are not visible.
    assert not v.project_base_points(np.array([[-5.0, 0.0, 0.0]]), MOUNT)[1][0]


def test_default_views_per_camera_model():
    assert default_view(FISHEYE).hfov_deg == 120.0 and default_view(DUAL).hfov_deg == 120.0
    native = native_hfov_deg(PINHOLE)
    assert 62 < native < 68  # 2 atan(320 / 525) = 62.7 degrees, widened by the barrel distortion
    assert default_view(PINHOLE).hfov_deg == 5 * math.floor(native / 5)
    assert default_view(PINHOLE, pitch_down_deg=5.0, hfov_deg=70.0) == TargetView(70.0, 5.0)


def test_plan_reads_only_the_front_lens_of_a_dual_fisheye():
    plan = build_plan(DUAL, MOUNT, default_view(DUAL), (640, 320), "bgr")
    x0, _, w, _ = plan.planes[0].crop
    assert x0 + w <= 320
    image = np.zeros((320, 640, 3), np.uint8)
    image[:, 320:] = 255  # the back lens: must not show up
    assert plan.apply_bgr(image).max() == 0


def test_plan_output_shape_and_layouts():
    view = default_view(FISHEYE)
    rng = np.random.default_rng(0)
    y = rng.integers(16, 235, (360, 640), dtype=np.uint8)
    u, v = (rng.integers(16, 240, (180, 320), dtype=np.uint8) for _ in range(2))
    yuv = build_plan(FISHEYE, MOUNT, view, (640, 360), "yuv420").apply_yuv420(y, u, v, yuv_to_bgr_matrix())
    gray = build_plan(FISHEYE, MOUNT, view, (640, 360), "gray").apply_gray(y)
    assert yuv.shape == gray.shape == (128, 352, 3) and yuv.dtype == gray.dtype == np.uint8
    assert (gray[..., 0] == gray[..., 2]).all()
    with pytest.raises(ValueError, match="layout"):
        build_plan(FISHEYE, MOUNT, view, (640, 360), "nv12")


def test_frames_of_another_size_scale_the_camera_or_fail_clearly():
    assert camera_for_frame(FISHEYE, (320, 180)) == FISHEYE.scaled(0.5)
    assert camera_for_frame(FISHEYE, (640, 360)) is FISHEYE
    with pytest.raises(CalibrationError, match="640x360 images but the frames are 640x480"):
        camera_for_frame(FISHEYE, (640, 480))


def test_map_cache_is_keyed_by_calibration_hash_view_size_and_layout():
    cache = MapCache(max_entries=2)
    a = Calibration(FISHEYE, MOUNT, "robot_a.json", "fleetdata_json")
    b = Calibration(FISHEYE, MOUNT, "robot_b.yaml", "camera_info_yaml")  # same geometry, another file
    view = default_view(FISHEYE)
    plan = cache.plan(a, view, (640, 360), "yuv420")
    assert cache.plan(b, view, (640, 360), "yuv420") is plan and (cache.hits, cache.misses) == (1, 1)
    cache.plan(a, replace(view, pitch_down_deg=5.0), (640, 360), "yuv420")
    cache.plan(a, view, (640, 360), "bgr")
    assert cache.misses == 3 and len(cache) == 2  # least recently used evicted
    assert cache.plan(a, view, (640, 360), "yuv420") is not plan
    with pytest.raises(CalibrationError, match="robot_a.json: calibration is for 640x360"):
        cache.plan(a, view, (100, 100), "bgr")


def test_colour_matrix_matches_libswscale():
    """Our YUV -> BGR (BT.601 limited range, FFmpeg's default) agrees with libswscale's conversion."""
    rng = np.random.default_rng(1)
    bgr = cv2.GaussianBlur(rng.integers(0, 256, (64, 96, 3), dtype=np.uint8), (0, 0), 3)
    frame = av.VideoFrame.from_ndarray(bgr, format="bgr24").reformat(format="yuv420p")
    y, u, v = (np.frombuffer(p, np.uint8).reshape(p.height, p.line_size)[:, : p.width] for p in frame.planes)
    full = cv2.merge([y, *(cv2.resize(c, (96, 64), interpolation=cv2.INTER_NEAREST) for c in (u, v))])
    ours = cv2.transform(full, yuv_to_bgr_matrix())
    theirs = frame.reformat(format="bgr24").to_ndarray()
    assert np.abs(ours.astype(int) - theirs).mean() < 3.0


@pytest.mark.parametrize("colorspace,color_range", [(2, 0), (1, 1), (1, 2), (9, 1)])
def test_colour_matrix_keeps_greys_grey_and_maps_the_range(colorspace: int, color_range: int):
    m = yuv_to_bgr_matrix(colorspace, color_range)
    black, white = (0, 255) if color_range == 2 else (16, 235)
    levels = np.array([[[black, 128, 128], [white, 128, 128], [(black + white) // 2, 128, 128]]], np.uint8)
    out = cv2.transform(levels, m)[0].astype(int)
    assert np.abs(out - out[:, :1]).max() <= 1  # B = G = R
    assert out[0, 0] <= 1 and out[1, 0] >= 254
