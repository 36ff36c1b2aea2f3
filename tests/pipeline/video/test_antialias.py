"""The remap's pre-filter against the supersampled oracle on high-detail synthetic fisheye images.

The oracle (bench.video): the exact map at 4x the output size, bilinear from the full
plane, area-averaged down by 4. The image: seeded 1/f noise (detail at every scale up to the
source's Nyquist limit), so a filter that is too weak aliases and one that is too strong blurs.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fleetdata.bench.video import fractal_noise, oracle_maps, oracle_view
from fleetdata.pipeline.video.camera import CameraMount, OpenCVFisheye
from fleetdata.pipeline.video.undistort import build_plan, local_scale_px, source_pixels
from fleetdata.pipeline.video.view import FISHEYE_HFOV_DEG, TargetView

# The Intel T265 calibration of issue #16 (wide, 848x800) and a fleet-like 1080p lens.
T265 = OpenCVFisheye(848, 800, 286.2, 286.3, 424.5, 400.1, -0.0075, 0.043, -0.041, 0.0077)
FLEET = OpenCVFisheye(1920, 1080, 557.0, 557.0, 960.0, 540.0, 0.02, -0.01, 0.002, -0.0005)
MOUNT = CameraMount(0.30, 0.0, 0.55, 0.0, 0.30, 0.0)
WIDE = TargetView(FISHEYE_HFOV_DEG)
NARROW = TargetView(60.0)


def _oracle(image: np.ndarray, camera: OpenCVFisheye, view: TargetView) -> np.ndarray:
    return oracle_view(image, oracle_maps(camera, MOUNT, view), view, 0)


def _ours(image: np.ndarray, camera: OpenCVFisheye, view: TargetView) -> np.ndarray:
    return build_plan(camera, MOUNT, view, (camera.width, camera.height), "gray").apply_gray(image)[..., 0]


def _median_halvings(image: np.ndarray, camera: OpenCVFisheye, view: TargetView) -> np.ndarray:
    """The filter this replaced: one pre-reduction for the whole view, floor(log2(median local
    scale)) exact halvings, then one bilinear remap at the output size."""
    uv, valid = source_pixels(camera, MOUNT, view)
    halvings = max(0, math.floor(math.log2(max(1.0, float(np.median(local_scale_px(uv, valid)))))))
    for _ in range(halvings):
        image = cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)
    step = 2**halvings
    mx, my = (np.where(valid, (uv[..., i] + 0.5) / step - 0.5, -64.0).astype(np.float32) for i in (0, 1))
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _detail(image: np.ndarray) -> float:
    """Mean absolute Laplacian: how much fine detail an output keeps."""
    return float(np.mean(np.abs(cv2.Laplacian(image.astype(np.float64), cv2.CV_64F))))


@pytest.fixture(scope="module")
def noise() -> dict[str, np.ndarray]:
    return {
        "t265": fractal_noise(T265.width, T265.height, seed=16),
        "fleet": fractal_noise(FLEET.width, FLEET.height, seed=16),
    }


@pytest.mark.parametrize("name,camera", [("t265", T265), ("fleet", FLEET)])
def test_wide_view_integrates_each_pixels_footprint(noise, name: str, camera: OpenCVFisheye):
    image = noise[name]
    oracle = _oracle(image, camera, WIDE)
    ours = cv2.PSNR(_ours(image, camera, WIDE), oracle)
    old = cv2.PSNR(_median_halvings(image, camera, WIDE), oracle)
    assert ours >= 40.0, (ours, old)
    assert ours >= old + 5.0, (ours, old)


def test_narrow_view_is_close_to_the_oracle_and_not_blurred(noise):
    image = noise["t265"]
    oracle = _oracle(image, T265, NARROW)
    ours = _ours(image, T265, NARROW)
    assert cv2.PSNR(ours, oracle) >= 40.0
    assert _detail(ours) >= 0.9 * _detail(oracle)


def test_chroma_is_filtered_at_its_own_scale(noise):
    """yuv420: the half-resolution chroma plane gets pyramid levels from its own map, one sample per
    output pixel; the JPEG output stores chroma as 2x2 means (4:2:0), which is where it is compared."""
    u = fractal_noise(FLEET.width // 2, FLEET.height // 2, seed=17)
    chroma = build_plan(FLEET, MOUNT, WIDE, (FLEET.width, FLEET.height), "yuv420").planes[1]
    uv, valid = source_pixels(FLEET, MOUNT, WIDE)
    maps = tuple(np.where(valid, (uv[..., i] + 0.5) / 2 - 0.5, -64.0).astype(np.float32) for i in (0, 1))
    unfiltered = cv2.remap(u, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=128)

    def stored(image: np.ndarray) -> np.ndarray:
        return cv2.resize(image, (WIDE.width_px // 2, WIDE.height_px // 2), interpolation=cv2.INTER_AREA)

    oracle = stored(oracle_view(u, oracle_maps(FLEET, MOUNT, WIDE, plane_scale=2), WIDE, 128))
    ours, old = cv2.PSNR(stored(chroma.apply(u, 128.0)), oracle), cv2.PSNR(stored(unfiltered), oracle)
    assert chroma.levels >= 1 and ours >= 39.0 and ours >= old + 2.0, (ours, old)


def test_output_is_byte_identical_run_to_run(noise):
    image = cv2.merge([noise["t265"]] * 3)
    plan = build_plan(T265, MOUNT, WIDE, (T265.width, T265.height), "bgr")
    first = plan.apply_bgr(image)
    assert first.tobytes() == plan.apply_bgr(image.copy()).tobytes()
    assert first.tobytes() == build_plan(T265, MOUNT, WIDE, (T265.width, T265.height), "bgr").apply_bgr(image).tobytes()
