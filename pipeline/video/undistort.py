"""One pass from a decoded frame to the target view: undistortion, resize and anti-aliasing in one remap.

A :class:`RemapPlan` is built once per (calibration, view, frame size, pixel layout) and applied to
every frame. Per source plane it does:

1. crop to the rectangle the view reads (the forward lens of a dual fisheye, say);
2. build a pyramid of exact 2x2 box reductions of the crop (``cv2.resize`` INTER_AREA, which has a
   fast path for exact halvings; the crop is aligned so that every level is one), laid out in one
   atlas image with border-value gaps between the levels;
3. one bilinear ``cv2.remap`` from the atlas at ``SUPERSAMPLING`` x the output size in each axis,
   with float32 maps (OpenCV 5's vectorised path for them measured faster than CV_16SC2 maps): each
   sample reads the pyramid level that matches its own footprint in the source, chosen per sample
   from the map's local Jacobian (:func:`mip_levels`; mip-mapping), so the pre-filter follows the
   local scale across the view (a 120-degree view of a fisheye spans 1 to 6 source pixels per
   output pixel);
4. a box reduction (INTER_AREA) of each SUPERSAMPLING x SUPERSAMPLING block to one output pixel, so
   every output pixel integrates its whole footprint (one sample per pixel from the nearest level
   alone stays 5 to 10 dB further from the reference on 1/f noise).

The reference it approximates is the exact map at 4x the output size, bilinear from the
full-resolution plane, area-averaged down by 4 (``fleetdata bench video`` reports the PSNR against it).

Layouts: ``yuv420`` (decoder output: full-resolution Y, half-resolution U and V, each plane remapped
straight to the output size, then one colour-matrix transform to BGR), ``bgr`` (decoded JPEG / PNG /
raw colour) and ``gray`` (mono8, replicated to BGR). Chroma gets pyramid levels chosen from its own
(half-resolution) map but one sample per output pixel: the 4:2:0 JPEG output stores chroma as the
mean of each 2x2 block of output pixels, which is that supersampling box; supersampling U and V
as well cost about 1 ms more per frame (+7 % over decoding) for 0.1 to 0.2 dB on the benchmark clip.
Output: (view.height_px, view.width_px, 3) uint8 BGR; output pixels whose ray misses the lens or the
image are black. The same plan and input give byte-identical output.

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
from dataclasses import dataclass, replace

import cv2
import numpy as np

from fleetdata.pipeline.video.calibration import Calibration, CalibrationError
from fleetdata.pipeline.video.camera import CameraModel, CameraMount, DualFisheye
from fleetdata.pipeline.video.view import TargetView
from fleetdata.schemas.view import Polyline

LAYOUTS = ("yuv420", "bgr", "gray")
_OUTSIDE = -64.0  # map coordinate for rays that miss the source: far enough out for BORDER_CONSTANT
_MAX_LEVEL = 6  # pyramid halvings at most (64 source pixels per sample)
_ATLAS_GAP_PX = 2  # border-value pixels between atlas levels: a bilinear read never mixes two levels
SUPERSAMPLING = 2  # samples per output pixel and axis for luma / single-plane layouts


def source_pixels(camera: CameraModel, mount: CameraMount | None, view: TargetView) -> tuple[np.ndarray, np.ndarray]:
    """Where each view pixel centre looks in the source image: ((H, W, 2) float64 source (u, v) in
    full-resolution pixels, (H, W) bool valid). A dual fisheye uses its front lens only."""
    R_base_view = view.R_base_optical()
    R_base_cam = (mount or CameraMount(0.0, 0.0, 0.0)).T_base_optical()[:3, :3]
    rays = view.pixel_rays().reshape(-1, 3) @ (R_base_cam.T @ R_base_view).T
    lens = camera.front if isinstance(camera, DualFisheye) else camera
    uv, valid = lens.project(rays)
    shape = (view.height_px, view.width_px)
    return uv.reshape(*shape, 2), valid.reshape(shape)


def _derivative(a: np.ndarray, axis: int) -> np.ndarray:
    """Central difference along ``axis`` (per grid step), one-sided where a neighbour is NaN, NaN where
    both are."""
    fwd = np.diff(a, axis=axis, append=np.nan)
    bwd = np.diff(a, axis=axis, prepend=np.nan)
    return np.where(np.isnan(fwd), bwd, np.where(np.isnan(bwd), fwd, (fwd + bwd) / 2))


def _jacobian(src_uv: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, ...]:
    """(du/dx, du/dy, dv/dx, dv/dy) of the map per grid step, (H, W) each, from valid neighbours only
    (rays that miss the lens hold meaningless coordinates); NaN where no neighbour is valid."""
    u = np.where(valid, src_uv[..., 0], np.nan)
    v = np.where(valid, src_uv[..., 1], np.nan)
    return _derivative(u, 1), _derivative(u, 0), _derivative(v, 1), _derivative(v, 0)


def local_scale_px(src_uv: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Source pixels per output pixel at each valid output pixel: sqrt(|det J|) of the map (1D array)."""
    du_dx, du_dy, dv_dx, dv_dy = _jacobian(src_uv, valid)
    det = np.abs(du_dx * dv_dy - du_dy * dv_dx)
    ok = valid & np.isfinite(det)
    return np.sqrt(det[ok])


def mip_levels(src_uv: np.ndarray, valid: np.ndarray, max_level: int = _MAX_LEVEL) -> np.ndarray:
    """Pyramid level (0 = full resolution, n = n exact halvings) each sample reads, (H, W) int.

    The filter a sample should have: its footprint, a box of one grid step mapped by the map's
    Jacobian J (covariance J J^T / 12), smoothed by the bilinear tent of one source pixel (1/6 on
    average): C = J J^T / 12 + I / 6. Bilinear reads of level k filter with about 4**k / 4 per axis
    (box 4**k / 12 plus tent 4**k / 6), so the level is the nearest integer to
    log4(4 * trace(C) / 2) = log2(|J|_F**2 / 6 + 2 / 3) / 2 (at a scale of s source pixels per step:
    level 0 up to s = 2, level 1 up to s = 4.7). The trace, not the largest eigenvalue: it measured
    closest to the supersampled oracle on wide fisheye views of 1/f noise.
    """
    du_dx, du_dy, dv_dx, dv_dy = _jacobian(src_uv, valid)
    frobenius_sq = du_dx**2 + du_dy**2 + dv_dx**2 + dv_dy**2
    level = np.floor(0.5 * np.log2(np.nan_to_num(frobenius_sq, nan=0.0) / 6 + 2 / 3) + 0.5)
    return np.clip(level, 0, max_level).astype(np.int64)


def _aligned_span(lo: float, hi: float, size: int, step: int) -> tuple[int, int]:
    """[start, start + length) covering [lo, hi] inside [0, size), start and length multiples of step.

    When size is not a multiple of step, its last size % step pixels are never read: rays landing
    there (under one coarsest-level pixel from the image edge) get the border value."""
    usable = (size // step) * step
    start = max(0, math.floor(lo / step) * step)
    end = min(usable, math.ceil(hi / step) * step)
    if end <= start:
        return 0, usable
    return start, end - start


def _atlas_layout(width: int, height: int, levels: int) -> tuple[tuple[int, int], tuple[tuple[int, int], ...]]:
    """Where the pyramid of a (width, height) crop with ``levels`` halvings lies in one image: level 0
    at the top left, levels 1.. stacked in a column to its right, _ATLAS_GAP_PX apart.
    Returns ((atlas width, atlas height), ((x, y) of each level's top-left corner, level 0 first))."""
    if levels == 0:
        return (width, height), ((0, 0),)
    x = width + _ATLAS_GAP_PX
    origins, y = [(0, 0)], 0
    for k in range(1, levels + 1):
        origins.append((x, y))
        y += (height >> k) + _ATLAS_GAP_PX
    return (x + (width >> 1), max(height, y - _ATLAS_GAP_PX)), tuple(origins)


@dataclass(frozen=True, eq=False)
class PlaneMap:
    """Crop (x, y, w, h) in this plane's pixels, a pyramid of ``levels`` 2x2 box reductions laid out in
    one atlas image, one bilinear remap from the atlas at ``supersampling`` x the output size, then
    a box reduction by ``supersampling`` to the output size."""

    crop: tuple[int, int, int, int]
    levels: int
    atlas_size: tuple[int, int]  # (w, h)
    origins: tuple[tuple[int, int], ...]  # (x, y) of level k in the atlas, k = 0..levels
    supersampling: int
    map_x: np.ndarray  # (S H_out, S W_out) float32 atlas column of each sample
    map_y: np.ndarray  # (S H_out, S W_out) float32 atlas row of each sample

    def atlas(self, plane: np.ndarray, fill: float | tuple[float, ...]) -> np.ndarray:
        """The cropped plane and its exact halvings (cv2.resize INTER_AREA fast path) in one image,
        ``fill`` between the levels; the crop itself (a view, no copy) when there is one level."""
        x0, y0, w, h = self.crop
        crop = plane[y0 : y0 + h, x0 : x0 + w]
        if self.levels == 0:
            return crop
        width, height = self.atlas_size
        atlas = np.empty((height, width) + plane.shape[2:], np.uint8)
        atlas[:h, :w] = crop
        atlas[h:, :w] = fill  # (only when the column of coarser levels is the taller)
        atlas[:, w:] = fill  # the gaps around the coarser levels; they are written over next
        previous = atlas[:h, :w]
        for k, (x, y) in enumerate(self.origins[1:], start=1):
            level = atlas[y : y + (h >> k), x : x + (w >> k)]
            cv2.resize(previous, (w >> k, h >> k), dst=level, interpolation=cv2.INTER_AREA)
            previous = level
        return atlas

    def apply(self, plane: np.ndarray, fill: float | tuple[float, ...]) -> np.ndarray:
        """(H, W[, C]) uint8 source plane -> (H_out, W_out[, C]) uint8."""
        out = cv2.remap(
            self.atlas(plane, fill),
            self.map_x,
            self.map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=fill,
        )
        if self.supersampling == 1:
            return out
        size = (out.shape[1] // self.supersampling, out.shape[0] // self.supersampling)
        return cv2.resize(out, size, interpolation=cv2.INTER_AREA)


def plane_map(src_uv: np.ndarray, valid: np.ndarray, plane_size: tuple[int, int], supersampling: int = 1) -> PlaneMap:
    """Build the PlaneMap for one source plane of ``plane_size`` (w, h) from the source coordinates, in
    that plane's pixels (pixel centres at integers), of a grid ``supersampling`` x finer than the
    output in each axis ((S H_out, S W_out, 2), the centres of the S x S sub-pixels of each output pixel)."""
    width, height = plane_size
    max_level = min(_MAX_LEVEL, max(0, int(math.log2(max(1, min(width, height) // 2)))))
    level = mip_levels(src_uv, valid, max_level)
    levels = int(level[valid].max()) if valid.any() else 0
    step = 2**levels
    pad = step + 1.0  # bilinear support plus one coarsest-level pixel
    if valid.any():
        u, v = src_uv[..., 0][valid], src_uv[..., 1][valid]
        x0, w = _aligned_span(float(u.min()) - pad, float(u.max()) + pad, width, step)
        y0, h = _aligned_span(float(v.min()) - pad, float(v.max()) + pad, height, step)
    else:
        x0, w = _aligned_span(0, width, width, step)
        y0, h = _aligned_span(0, height, height, step)
    atlas_size, origins = _atlas_layout(w, h, levels)
    # Exact halvings map a pixel centre u to (u + 0.5) / 2 - 0.5; k of them to (u + 0.5) / 2**k - 0.5.
    scale = 2.0**level
    lx = (src_uv[..., 0] - x0 + 0.5) / scale - 0.5
    ly = (src_uv[..., 1] - y0 + 0.5) / scale - 0.5
    # A bilinear read at [-1, n] touches only the level and the fill around it; past that it would
    # reach the next level (rays in the last pixels of an image edge that the aligned crop drops).
    inside = valid & (lx >= -1) & (lx <= (w / scale)) & (ly >= -1) & (ly <= (h / scale))
    ox, oy = (np.array(c, np.float64)[level] for c in zip(*origins))
    map_x = np.where(inside, ox + lx, _OUTSIDE).astype(np.float32)
    map_y = np.where(inside, oy + ly, _OUTSIDE).astype(np.float32)
    return PlaneMap((x0, y0, w, h), levels, atlas_size, origins, supersampling, map_x, map_y)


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
    rows = np.array(
        [[1.0, 2 * (1 - kb), 0.0], [1.0, -2 * kb * (1 - kb) / kg, -2 * kr * (1 - kr) / kg], [1.0, 0.0, 2 * (1 - kr)]]
    )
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
    # Share of the view's (supersampled) pixel rays that land on the source image through the lens;
    # the rest render black (a view that looks past the image's edge or the lens circle).
    coverage: float = 1.0
    boundary: tuple[Polyline, ...] = ()  # where those pixels end (valid_boundary); () at full coverage

    def apply_yuv420(
        self, y: np.ndarray, u: np.ndarray, v: np.ndarray, bgr_matrix: np.ndarray, full_range: bool = False
    ) -> np.ndarray:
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
        raise CalibrationError(
            f"calibration is for {camera.width}x{camera.height} images but the frames "
            f"are {w}x{h} (not a uniform resize)"
        )
    return scaled


def supersampled(view: TargetView, factor: int) -> TargetView:
    """``view`` with ``factor`` x the pixels per axis: its pixel centres are those of the factor x factor
    sub-pixels of each ``view`` pixel (the box reduction by ``factor`` maps them back)."""
    return replace(view, width_px=view.width_px * factor, height_px=view.height_px * factor)


def valid_boundary(valid: np.ndarray, factor: int = 1) -> tuple[Polyline, ...]:
    """Where the True samples of ``valid`` (a view's per-sample mask at ``factor`` samples per view
    pixel and axis) meet the False ones: polylines in view pixel coordinates (u, v), the outer
    outlines of the True regions without their runs along the image's own edges (a region bounded
    only by seeing pixels is one closed polyline, its first point repeated at the end), simplified
    to within half a view pixel and rounded to 1/1000 px; () when every sample is valid (or none
    is). Deterministic (OpenCV's border following, in its fixed scan order)."""
    if valid.all() or not valid.any():
        return ()
    h, w = valid.shape
    contours, _ = cv2.findContours(valid.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    lines = []
    for contour in contours:
        points = cv2.approxPolyDP(contour, 0.5 * factor, True).reshape(-1, 2)
        nxt = np.roll(points, -1, axis=0)
        # edge i (point i to i + 1) runs along the image's edge: both ends on the same side
        along = ((points[:, 0] == nxt[:, 0]) & np.isin(points[:, 0], (0, w - 1))) | (
            (points[:, 1] == nxt[:, 1]) & np.isin(points[:, 1], (0, h - 1))
        )
        if not along.any():
            chains = [np.vstack([points, points[:1]])]
        else:  # start after an edge along the image's edge; cut the ring at every such edge
            start = int(np.flatnonzero(along)[-1]) + 1
            order = np.roll(np.arange(len(points)), -start)
            chains, chain = [], [points[order[0]]]
            for i in order:
                if along[i]:
                    chains.append(np.array(chain))
                    chain = [nxt[i]]
                else:
                    chain.append(nxt[i])
        for part in chains:
            if len(part) >= 2:
                uv = np.round((part.astype(np.float64) + 0.5) / factor - 0.5, 3)
                lines.append(tuple((float(u), float(v)) for u, v in uv))
    return tuple(lines)


def build_plan(
    camera: CameraModel, mount: CameraMount | None, view: TargetView, frame_size: tuple[int, int], layout: str
) -> RemapPlan:
    """Plan the remap of ``layout`` frames of ``frame_size`` (w, h) into ``view`` (see module docstring)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; known: {LAYOUTS}")
    camera = camera_for_frame(camera, frame_size)
    w, h = frame_size
    fine_uv, fine_valid = source_pixels(camera, mount, supersampled(view, SUPERSAMPLING))
    main = plane_map(fine_uv, fine_valid, (w, h), SUPERSAMPLING)
    coverage, boundary = float(fine_valid.mean()), valid_boundary(fine_valid, SUPERSAMPLING)
    if layout != "yuv420":
        return RemapPlan(layout, (w, h), view, (main,), coverage, boundary)
    uv, valid = source_pixels(camera, mount, view)
    chroma = plane_map((uv + 0.5) / 2 - 0.5, valid, ((w + 1) // 2, (h + 1) // 2))
    return RemapPlan(layout, (w, h), view, (main, chroma), coverage, boundary)


class MapCache:
    """Remap plans by (calibration hash, view id, frame size, layout), least recently used evicted.

    Explicit and owned by the caller (one per worker process, say): no global state. Building a plan
    costs about 0.1 s for a 1080p fisheye (rays of the supersampled grid); applying it is the
    per-frame work.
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
