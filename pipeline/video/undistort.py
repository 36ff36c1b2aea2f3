"""One pass from a decoded frame to the target view: undistortion, resize and anti-aliasing in one remap.

A :class:`RemapPlan` is built once per (calibration, view, frame size, pixel layout) and applied to
every frame. Per source plane it does:

1. crop to the rectangle the view reads (the forward lens of a dual fisheye, say);
2. ``halvings`` exact 2x2 box reductions (``cv2.resize`` INTER_AREA, which has a fast path for
   exact halvings): the anti-aliasing. The count is chosen from the map's own local scale so that
   the remap then steps about one reduced pixel per output pixel where most of the view lies;
3. one bilinear ``cv2.remap`` with a fixed-point map (``cv2.convertMaps`` CV_16SC2, 1/32 px) into the
   output size.

Layouts: ``yuv420`` (decoder output: full-resolution Y, half-resolution U and V, each plane remapped
straight to the output size, then one colour-matrix transform to BGR), ``bgr`` (decoded JPEG / PNG /
raw colour) and ``gray`` (mono8, replicated to BGR). Output: (view.height_px, view.width_px, 3) uint8
BGR; output pixels whose ray misses the lens or the image are black.

Geometry: the ray of view pixel (u, v) in the view's optical frame goes to the robot base frame
(``TargetView.R_base_optical``) and into the physical camera's optical frame (``CameraMount``; no
mount = camera body aligned with the base), where the camera model projects it to source pixels.
Both centres coincide, so the map is a pure rotation plus the two lens models. U/V sample positions
are taken as centred between luma pixels (JPEG / MPEG-1 siting); the error for MPEG-2 siting is a
quarter chroma pixel, under 0.1 output pixels after the downscale.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.video.calibration import Calibration, CalibrationError
from pipeline.video.camera import CameraModel, CameraMount, DualFisheye
from pipeline.video.view import TargetView

LAYOUTS = ("yuv420", "bgr", "gray")
_OUTSIDE = -64.0  # map coordinate for rays that miss the source: far enough out for BORDER_CONSTANT
_MAX_HALVINGS = 6


def source_pixels(camera: CameraModel, mount: CameraMount | None, view: TargetView
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Where each view pixel centre looks in the source image: ((H, W, 2) float64 source (u, v) in
    full-resolution pixels, (H, W) bool valid). A dual fisheye uses its front lens only."""
    R_base_view = view.R_base_optical()
    R_base_cam = (mount or CameraMount(0.0, 0.0, 0.0)).T_base_optical()[:3, :3]
    rays = view.pixel_rays().reshape(-1, 3) @ (R_base_cam.T @ R_base_view).T
    lens = camera.front if isinstance(camera, DualFisheye) else camera
    uv, valid = lens.project(rays)
    shape = (view.height_px, view.width_px)
    return uv.reshape(*shape, 2), valid.reshape(shape)


def local_scale_px(src_uv: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Source pixels per output pixel at each valid output pixel: sqrt(|det J|) of the map (1D array)."""
    du_dx, du_dy = np.gradient(src_uv[..., 0], axis=(1, 0))
    dv_dx, dv_dy = np.gradient(src_uv[..., 1], axis=(1, 0))
    det = np.abs(du_dx * dv_dy - du_dy * dv_dx)
    ok = valid & np.isfinite(det)
    return np.sqrt(det[ok])


def choose_halvings(scale_px: np.ndarray) -> int:
    """Power-of-two pre-reduction: the largest n with 2**n <= the median local scale (so the bilinear
    remap steps 1..2 reduced pixels per output pixel over most of the view)."""
    if scale_px.size == 0:
        return 0
    return int(np.clip(math.floor(math.log2(max(float(np.median(scale_px)), 1.0))), 0, _MAX_HALVINGS))


def _aligned_span(lo: float, hi: float, size: int, step: int) -> tuple[int, int]:
    """[start, start + length) covering [lo, hi] inside [0, size), start and length multiples of step.

    When size is not a multiple of step, its last size % step pixels are never read: rays landing
    there (under one reduced pixel from the image edge) get the border value."""
    usable = (size // step) * step
    start = max(0, math.floor(lo / step) * step)
    end = min(usable, math.ceil(hi / step) * step)
    if end <= start:
        return 0, usable
    return start, end - start


@dataclass(frozen=True, eq=False)
class PlaneMap:
    """Crop (x, y, w, h) in this plane's pixels, ``halvings`` 2x2 box reductions, then a fixed-point remap."""

    crop: tuple[int, int, int, int]
    halvings: int
    map_xy: np.ndarray  # (H_out, W_out, 2) int16, cv2.convertMaps CV_16SC2 part 1
    map_frac: np.ndarray  # (H_out, W_out) uint16, part 2 (interpolation table index)

    def apply(self, plane: np.ndarray, fill: float | tuple[float, ...]) -> np.ndarray:
        """(H, W[, C]) uint8 source plane -> (H_out, W_out[, C]) uint8."""
        x0, y0, w, h = self.crop
        img = plane[y0:y0 + h, x0:x0 + w]
        for _ in range(self.halvings):
            img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
        return cv2.remap(img, self.map_xy, self.map_frac, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=fill)


def plane_map(src_uv: np.ndarray, valid: np.ndarray, plane_size: tuple[int, int], halvings: int | None = None
              ) -> PlaneMap:
    """Build the PlaneMap for one source plane of ``plane_size`` (w, h) from per-output-pixel source
    coordinates in that plane's pixels (pixel centres at integers)."""
    width, height = plane_size
    if halvings is None:
        halvings = choose_halvings(local_scale_px(src_uv, valid))
    halvings = min(halvings, max(0, int(math.log2(max(1, min(width, height) // 2)))))
    step = 2 ** halvings
    pad = step + 1.0  # bilinear support plus one reduced pixel
    if valid.any():
        u, v = src_uv[..., 0][valid], src_uv[..., 1][valid]
        x0, w = _aligned_span(float(u.min()) - pad, float(u.max()) + pad, width, step)
        y0, h = _aligned_span(float(v.min()) - pad, float(v.max()) + pad, height, step)
    else:
        x0, w = _aligned_span(0, width, width, step)
        y0, h = _aligned_span(0, height, height, step)
    # Exact halvings map a pixel centre u to (u + 0.5) / 2 - 0.5; n of them to (u + 0.5) / 2**n - 0.5.
    mx = np.where(valid, (src_uv[..., 0] - x0 + 0.5) / step - 0.5, _OUTSIDE).astype(np.float32)
    my = np.where(valid, (src_uv[..., 1] - y0 + 0.5) / step - 0.5, _OUTSIDE).astype(np.float32)
    map_xy, map_frac = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    return PlaneMap((x0, y0, w, h), halvings, map_xy, map_frac)


def yuv_to_bgr_matrix(colorspace: int = 2, color_range: int = 0) -> np.ndarray:
    """(3, 4) affine matrix taking (Y, U, V, 1) to (B, G, R), for cv2.transform.

    ``colorspace`` / ``color_range`` are FFmpeg's AVColorSpace / AVColorRange codes, as PyAV reports
    them: 1 = BT.709, 9/10 = BT.2020, anything else BT.601 (also FFmpeg's default when unspecified);
    range 2 = full (JPEG), else limited (16..235 luma, 16..240 chroma).
    """
    kr, kb = {1: (0.2126, 0.0722), 9: (0.2627, 0.0593), 10: (0.2627, 0.0593)}.get(colorspace, (0.299, 0.114))
    kg = 1.0 - kr - kb
    y_gain, c_gain, y_off = (1.0, 1.0, 0.0) if color_range == 2 else (255 / 219, 255 / 224, 16.0)
    # Rows B, G, R in terms of (Y', Cb, Cr) with Y' = y_gain (Y - y_off), Cb = c_gain (U - 128), ...
    rows = np.array([[1.0, 2 * (1 - kb), 0.0],
                     [1.0, -2 * kb * (1 - kb) / kg, -2 * kr * (1 - kr) / kg],
                     [1.0, 0.0, 2 * (1 - kr)]])
    m = rows * np.array([y_gain, c_gain, c_gain])
    offset = -(m @ np.array([y_off, 128.0, 128.0]))
    return np.hstack([m, offset[:, None]])


@dataclass(frozen=True, eq=False)
class RemapPlan:
    """Everything needed to turn one decoded frame of ``layout`` and size into the target view."""

    layout: str
    frame_size: tuple[int, int]  # (w, h) of the full-resolution frame (luma for yuv420)
    view: TargetView
    planes: tuple[PlaneMap, ...]  # yuv420: (luma, chroma); bgr, gray: (image,)

    def apply_yuv420(self, y: np.ndarray, u: np.ndarray, v: np.ndarray, bgr_matrix: np.ndarray,
                     full_range: bool = False) -> np.ndarray:
        """Y (H, W), U and V (H/2, W/2) uint8 planes -> (h, w, 3) uint8 BGR view."""
        luma, chroma = self.planes
        black = 0.0 if full_range else 16.0
        yuv = cv2.merge([luma.apply(y, black), chroma.apply(u, 128.0), chroma.apply(v, 128.0)])
        return cv2.transform(yuv, bgr_matrix)

    def apply_bgr(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 BGR -> (h, w, 3) uint8 BGR view."""
        return self.planes[0].apply(image, (0, 0, 0))

    def apply_gray(self, image: np.ndarray) -> np.ndarray:
        """(H, W) uint8 -> (h, w, 3) uint8 BGR view (grey replicated)."""
        return cv2.cvtColor(self.planes[0].apply(image, 0), cv2.COLOR_GRAY2BGR)


def camera_for_frame(camera: CameraModel, frame_size: tuple[int, int]) -> CameraModel:
    """The camera model for frames of ``frame_size`` (w, h): itself, or scaled when the frames are a
    uniformly resized version of the calibrated image; otherwise CalibrationError."""
    w, h = frame_size
    if (camera.width, camera.height) == (w, h):
        return camera
    scaled = camera.scaled(w / camera.width)
    if (scaled.width, scaled.height) != (w, h):
        raise CalibrationError(f"calibration is for {camera.width}x{camera.height} images but the frames "
                               f"are {w}x{h} (not a uniform resize)")
    return scaled


def build_plan(camera: CameraModel, mount: CameraMount | None, view: TargetView, frame_size: tuple[int, int],
               layout: str, halvings: int | None = None) -> RemapPlan:
    """Plan the remap of ``layout`` frames of ``frame_size`` (w, h) into ``view`` (see module docstring).
    ``halvings`` overrides the luma pre-reduction (chroma, at half resolution, uses one fewer)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; known: {LAYOUTS}")
    uv, valid = source_pixels(camera_for_frame(camera, frame_size), mount, view)
    w, h = frame_size
    main = plane_map(uv, valid, (w, h), halvings)
    if layout != "yuv420":
        return RemapPlan(layout, (w, h), view, (main,))
    chroma_uv = (uv + 0.5) / 2 - 0.5
    chroma = plane_map(chroma_uv, valid, ((w + 1) // 2, (h + 1) // 2), max(0, main.halvings - 1))
    return RemapPlan(layout, (w, h), view, (main, chroma))


class MapCache:
    """Remap plans by (calibration hash, view id, frame size, layout), least recently used evicted.

    Explicit and owned by the caller (one per worker process, say): no global state. Building a plan
    costs a few milliseconds; applying it is the per-frame work.
    """

    def __init__(self, max_entries: int = 64):
        self.max_entries = max_entries
        self.hits = 0
        self.misses = 0
        self._plans: OrderedDict[tuple, RemapPlan] = OrderedDict()

    def plan(self, calibration: Calibration, view: TargetView, frame_size: tuple[int, int], layout: str) -> RemapPlan:
        """The plan for frames of ``frame_size`` (w, h) and ``layout``, built on first use; raises
        CalibrationError (naming the calibration file) when the frames do not fit the calibration."""
        key = (calibration.calibration_hash, view.view_id, tuple(frame_size), layout)
        found = self._plans.get(key)
        if found is not None:
            self.hits += 1
            self._plans.move_to_end(key)
            return found
        self.misses += 1
        try:
            plan = build_plan(calibration.camera, calibration.mount, view, frame_size, layout)
        except CalibrationError as exc:
            raise CalibrationError(f"{calibration.path}: {exc}") from exc
        self._plans[key] = plan
        if len(self._plans) > self.max_entries:
            self._plans.popitem(last=False)
        return plan

    def __len__(self) -> int:
        return len(self._plans)
