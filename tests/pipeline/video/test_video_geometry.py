"""Geometry of the one-pass remap against the sample generator's ground truth.

Frames are rendered by the generator's Renderer (true camera models and mounts) in a scene whose
sidewalk tile joints are straight 3D lines at known places; our 352x128 output must show them
straight (max deviation from a fitted line < 1 px) and where the target pinhole view puts them
(< 1 px), for each camera model. Known 3D points, drawn as small blobs where the generator projects
them, must land where the target view predicts them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import av
import cv2
import numpy as np
import pytest

from fleetdata.bench.video import naive_rectification
from fleetdata.pipeline.sample_data.generate import instance_calibration
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.scene import Scene, make_scene
from fleetdata.pipeline.video.camera import CameraMount, camera_from_dict
from fleetdata.pipeline.video.undistort import build_plan, local_scale_px, mip_levels, source_pixels, yuv_to_bgr_matrix
from fleetdata.pipeline.video.view import TargetView, default_view

JOINT_M = 0.10  # wide joints: a clear, symmetric dark line to locate to a fraction of a pixel


@dataclass(frozen=True)
class Rig:
    name: str
    renderer: Renderer
    view: TargetView
    pose: tuple[float, float, float]  # robot x, y (world, metres), yaw (rad)

    @property
    def camera(self):
        return self.renderer.camera

    @property
    def mount(self) -> CameraMount:
        return self.renderer.mount

    def frame(self) -> np.ndarray:
        return self.renderer.render(*self.pose, 0.0)

    def to_base(self, points_world: np.ndarray) -> np.ndarray:
        x, y, yaw = self.pose
        c, s = math.cos(yaw), math.sin(yaw)
        d = points_world - (x, y, 0.0)
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


@pytest.fixture(scope="module")
def scene() -> tuple[Scene, np.ndarray]:
    """Sidewalk without objects or grass, and a noise-free texture (each texel its material colour)."""
    s = replace(
        make_scene(np.random.default_rng(11)), joint_width_m=JOINT_M, posts=(), pedestrians=(), grass_patches=()
    )
    centres = (np.arange(s.texture_size) + 0.5) * s.texel_m
    texture = np.asarray(s.material_bgr, np.uint8)[s.ground_material(centres[None, :], centres[:, None])]
    return s, texture


def _pose(s: Scene) -> tuple[float, float, float]:
    """On a sidewalk block, centred on a tile row, with 8 m of sidewalk ahead."""
    ty = s.tile_offset_xy_m[1]
    y = ty + s.tile_m * round((s.road_offset_xy_m[1] + 15.8 - ty) / s.tile_m) + s.tile_m / 2
    return s.road_offset_xy_m[0] + 8.0, y, 0.0


@pytest.fixture(scope="module")
def rigs(scene) -> dict[str, Rig]:
    s, texture = scene
    out = {}
    fleet = camera_from_dict(instance_calibration(0, "fleet", "fleet-geom", 1.0, (1920, 1080))["camera"])
    # An unusual mounting (pitched 25 degrees, rolled 3, yawed 2): the view must still be level.
    tilted = CameraMount(0.3, 0.0, 0.55, roll_rad=math.radians(3), pitch_rad=math.radians(25), yaw_rad=math.radians(2))
    for name, cam, mount in [
        ("fisheye", fleet, tilted),
        *[
            (name, camera_from_dict(c["camera"]), CameraMount.from_dict(c["mount"]))
            for name, c in [
                ("pinhole", instance_calibration(0, "scand_jackal", "jackal-geom", 1.0, (1920, 1080))),
                ("dual_fisheye", instance_calibration(0, "sacson", "sacson-geom", 1.0, (1920, 1080))),
            ]
        ],
    ]:
        out[name] = Rig(name, Renderer(cam, mount, s, texture), default_view(cam), _pose(s))
    return out


def _sample(gray: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of gray at float (u, v) points (..., 2)."""
    flat = points.reshape(-1, 1, 2).astype(np.float32)
    return cv2.remap(gray, flat[..., 0].copy(), flat[..., 1].copy(), cv2.INTER_LINEAR).reshape(points.shape[:-1])


def joint_lines(s: Scene, pose) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """World points (every 5 cm) along the tile joints in front of the robot, away from crossings:
    ('forward' lines y = const, 'cross' lines x = const), with the ground direction across each line."""
    x0, y0, _ = pose
    t = s.tile_m
    ty, tx = s.tile_offset_xy_m[1], s.tile_offset_xy_m[0]
    ys = ty + t * np.arange(math.floor((y0 - 6 - ty) / t), math.ceil((y0 + 6 - ty) / t) + 1)
    xs = tx + t * np.arange(math.ceil((x0 + 1.0 - tx) / t), math.floor((x0 + 8.0 - tx) / t) + 1)
    lines = []
    for y in ys:
        along = np.arange(x0 + 1.0, x0 + 8.0, 0.05)
        along = along[np.min(np.abs(along[:, None] - xs[None, :]), axis=1) > 0.25]
        lines.append(("forward", np.stack([along, np.full_like(along, y), 0 * along], 1), np.array([0.0, 1, 0])))
    for x in xs:
        along = np.arange(y0 - 6.0, y0 + 6.0, 0.05)
        along = along[np.min(np.abs(along[:, None] - ys[None, :]), axis=1) > 0.25]
        lines.append(("cross", np.stack([np.full_like(along, x), along, 0 * along], 1), np.array([1.0, 0, 0])))
    return lines


def measure_lines(rig: Rig, s: Scene, output_bgr: np.ndarray) -> list[dict]:
    """Locate each joint line in the output and compare it with the target view's projection.

    Per predicted point: an intensity profile across the line, its dark dip (against a linear
    background fitted outside the joint) located by its centroid; detections averaged in fours.
    Returns per line: detected points, max deviation from their own fitted line ('straight_px') and
    max distance of the predicted points from that fitted line ('offset_px')."""
    gray = cv2.cvtColor(output_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    h, w = gray.shape
    results = []
    for kind, world, across in joint_lines(s, rig.pose):
        base = rig.to_base(world)
        uv, ok = rig.view.project_base_points(base, rig.mount)
        edge_a, _ = rig.view.project_base_points(base + across * JOINT_M / 2, rig.mount)
        edge_b, _ = rig.view.project_base_points(base - across * JOINT_M / 2, rig.mount)
        tangent = np.gradient(uv, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        width_px = np.abs(np.sum((edge_a - edge_b) * normal, axis=1))
        ok &= (
            (width_px > 0.5)
            & (width_px < 5)
            & (uv[:, 0] > 6)
            & (uv[:, 0] < w - 7)
            & (uv[:, 1] > 6)
            & (uv[:, 1] < h - 7)
        )
        found, predicted = [], []
        for p, n, wp in zip(uv[ok], normal[ok], width_px[ok]):
            inner = wp / 2 + 1.5
            t = np.arange(-(inner + 2.5), inner + 2.5 + 1e-9, 0.1)
            profile = _sample(gray, p[None, :] + t[:, None] * n[None, :])
            outside = np.abs(t) >= inner
            slope, offset = np.polyfit(t[outside], profile[outside], 1)
            dip = np.where(outside, 0.0, np.maximum(slope * t + offset - profile, 0.0))
            if dip.max() < 30:  # no clear joint here (far away, or at the image border)
                continue
            found.append(p + n * np.sum(dip * t) / np.sum(dip))
            predicted.append(p)
        k = len(found) // 4 * 4
        if k < 20:
            continue
        found = np.asarray(found[:k]).reshape(-1, 4, 2).mean(axis=1)
        predicted = np.asarray(predicted[:k]).reshape(-1, 4, 2).mean(axis=1)
        centre = found.mean(axis=0)
        line_normal = np.linalg.svd(found - centre)[2][1]
        results.append(
            {
                "kind": kind,
                "points": len(found),
                "straight_px": float(np.abs((found - centre) @ line_normal).max()),
                "offset_px": float(np.abs((predicted - centre) @ line_normal).max()),
            }
        )
    return results


def _yuv420(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BGR -> Y, U, V planes as an H.264 encoder gets them (libswscale, BT.601 limited range)."""
    frame = av.VideoFrame.from_ndarray(bgr, format="bgr24").reformat(format="yuv420p")
    return tuple(np.frombuffer(p, np.uint8).reshape(p.height, p.line_size)[:, : p.width].copy() for p in frame.planes)


def _view(rig: Rig, image: np.ndarray, layout: str, camera=None, mount=None) -> np.ndarray:
    h, w = image.shape[:2]
    plan = build_plan(camera or rig.camera, mount or rig.mount, rig.view, (w, h), layout)
    if layout == "yuv420":
        return plan.apply_yuv420(*_yuv420(image), yuv_to_bgr_matrix())
    return plan.apply_bgr(image)


@pytest.mark.parametrize(
    "name,layout", [("fisheye", "bgr"), ("fisheye", "yuv420"), ("pinhole", "bgr"), ("dual_fisheye", "bgr")]
)
def test_straight_3d_lines_come_out_straight_where_the_view_predicts(rigs, scene, name: str, layout: str):
    rig = rigs[name]
    lines = measure_lines(rig, scene[0], _view(rig, rig.frame(), layout))
    assert len(lines) >= 4 and {"forward", "cross"} <= {r["kind"] for r in lines}, lines
    for r in lines:
        assert r["straight_px"] < 1.0, r
        assert r["offset_px"] < 1.0, r


@pytest.mark.parametrize("wrong", ["k1 off by 0.02", "mount roll ignored"])
def test_line_check_catches_a_wrong_lens_or_mount(rigs, scene, wrong: str):
    rig = rigs["fisheye"]
    if wrong.startswith("k1"):
        out = _view(rig, rig.frame(), "bgr", camera=replace(rig.camera, k1=rig.camera.k1 + 0.02))
    else:
        out = _view(rig, rig.frame(), "bgr", mount=replace(rig.mount, roll_rad=0.0))
    lines = measure_lines(rig, scene[0], out)
    assert max(max(r["straight_px"], r["offset_px"]) for r in lines) > 1.0


def _blob_points(rig: Rig) -> np.ndarray:
    """World points spread over the view (on the ground and above it), at least 14 px apart in it."""
    x0, y0, _ = rig.pose
    cands = [
        (x0 + d, y0 + d * math.tan(math.radians(a)), z)
        for d in (1.5, 2.5, 4.0, 7.0)
        for a in np.linspace(-50, 50, 9)
        for z in (0.0, 0.5, 1.0, 1.6)
    ]
    world = np.array(cands)
    uv, ok = rig.view.project_base_points(rig.to_base(world), rig.mount)
    _, in_source = rig.renderer.project_world_points(world, *rig.pose)
    ok &= (
        in_source
        & (uv[:, 0] > 8)
        & (uv[:, 0] < rig.view.width_px - 9)
        & (uv[:, 1] > 8)
        & (uv[:, 1] < rig.view.height_px - 9)
    )
    chosen: list[int] = []
    for i in np.flatnonzero(ok):
        if all(np.linalg.norm(uv[i] - uv[j]) > 14 for j in chosen):
            chosen.append(i)
    return world[chosen]


@pytest.mark.parametrize(
    "name,layout", [("fisheye", "bgr"), ("fisheye", "yuv420"), ("pinhole", "bgr"), ("dual_fisheye", "bgr")]
)
def test_known_3d_points_land_where_the_target_view_predicts(rigs, name: str, layout: str):
    rig = rigs[name]
    world = _blob_points(rig)
    assert len(world) >= 12
    src, _ = rig.renderer.project_world_points(world, *rig.pose)
    predicted, _ = rig.view.project_base_points(rig.to_base(world), rig.mount)
    # Blob size: 1.5 output pixels, in source pixels from the local scale around each point.
    nudged, _ = rig.renderer.project_world_points(world + (0.0, 0.01, 0.0), *rig.pose)
    nudged_view, _ = rig.view.project_base_points(rig.to_base(world + (0.0, 0.01, 0.0)), rig.mount)
    sigma = 1.5 * np.linalg.norm(nudged - src, axis=1) / np.linalg.norm(nudged_view - predicted, axis=1)
    cam = rig.camera
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float32), np.arange(cam.height, dtype=np.float32))
    image = np.zeros((cam.height, cam.width), np.float32)
    for (su, sv), sg in zip(src, sigma):
        r = int(4 * sg) + 2
        a, b = max(0, int(sv) - r), max(0, int(su) - r)
        image[a : int(sv) + r, b : int(su) + r] += 200 * np.exp(
            -((u[a : int(sv) + r, b : int(su) + r] - su) ** 2 + (v[a : int(sv) + r, b : int(su) + r] - sv) ** 2)
            / (2 * sg * sg)
        )
    image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    out = cv2.cvtColor(_view(rig, cv2.merge([image] * 3), layout), cv2.COLOR_BGR2GRAY).astype(np.float64)
    errors = []
    for pu, pv in predicted:
        a, b = int(round(pv)) - 6, int(round(pu)) - 6
        win = out[a : a + 13, b : b + 13]
        win = np.maximum(win - np.median(out), 0)
        gv, gu = np.mgrid[a : a + 13, b : b + 13]
        errors.append(math.hypot(np.sum(win * gu) / win.sum() - pu, np.sum(win * gv) / win.sum() - pv))
    assert max(errors) < 1.0, errors
    assert np.median(errors) < 0.2, errors  # no half-pixel convention slip hides under the 1 px bound


def test_fisheye_pre_filter_levels_are_chosen_from_the_map(rigs):
    rig = rigs["fisheye"]
    uv, valid = source_pixels(rig.camera, rig.mount, rig.view)
    scale, levels = local_scale_px(uv, valid), mip_levels(uv, valid)[valid]
    assert 2 <= np.median(scale) < 8 and levels.max() >= 1
    assert np.corrcoef(scale, levels)[0, 1] > 0.5  # coarser levels where the map compresses more
    small = rig.camera.scaled(1 / 6)
    uv, valid = source_pixels(small, rig.mount, rig.view)
    assert mip_levels(uv, valid)[valid].max() == 0


def test_one_pass_matches_full_size_undistort_then_resize(rigs):
    """Against the naive path (full-size cv2.fisheye remap, then INTER_AREA): close, so the anti-aliasing
    holds up; the benchmark measures the same over a whole clip."""
    rig = rigs["fisheye"]
    image = rig.frame()
    cam, view = rig.camera, rig.view
    R, P = naive_rectification(rig.mount, view, (cam.width, cam.height))
    m1, m2 = cv2.fisheye.initUndistortRectifyMap(cam.K, cam.D, R, P, (cam.width, cam.height), cv2.CV_16SC2)
    naive = cv2.resize(
        cv2.remap(image, m1, m2, cv2.INTER_LINEAR), (view.width_px, view.height_px), interpolation=cv2.INTER_AREA
    )
    for layout in ("bgr", "yuv420"):
        assert cv2.PSNR(_view(rig, image, layout), naive) > 30.0
