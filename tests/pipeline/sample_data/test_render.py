"""Synthetic scene and renderer: determinism, geometry against the camera models, ground texture."""

import dataclasses
import math

import numpy as np
import pytest

from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.scene import Material, Pedestrian, Post, Scene, make_scene
from fleetdata.pipeline.video.camera import CameraMount, DualFisheye, OpenCVFisheye, PinholeRadtan

FISHEYE = OpenCVFisheye(1920, 1080, 561.3, 559.8, 961.2, 538.4, 0.021, -0.0062, 0.0013, -0.00021).scaled(0.25)
PINHOLE = PinholeRadtan(640, 480, 502.1, 499.7, 321.4, 238.6, -0.12, 0.03, 0.0006, -0.0004)
LENS = OpenCVFisheye(640, 640, 190.0, 190.5, 319.2, 320.4, 0.03, -0.01, 0.002, 0.0, math.radians(97))
DUAL = DualFisheye(1280, 640, LENS, dataclasses.replace(LENS, cx=320.6, cy=318.9))
# camera, mount, and the ground distance d (m) within which a pixel spans under 1.5 cm along the
# viewing direction (d^2 / (lens height * focal length)), so the pixel nearest a 2 cm joint's centre
# line lies on the joint.
RIGS = {
    "fisheye": (FISHEYE, CameraMount(0.30, 0.0, 0.55, 0.0, 0.30, 0.0), 1.1),
    "pinhole": (PINHOLE, CameraMount(0.20, 0.0, 0.50, 0.0, 0.25, 0.0), 1.9),
    "dual": (DUAL, CameraMount(0.0, 0.0, 0.90, 0.0, 0.10, 0.0), 1.6),
}
T_S = 3.0
YAW = 0.35
MAGENTA, CYAN, RED, YELLOW, BLUE = (255, 0, 255), (255, 255, 0), (0, 0, 255), (0, 255, 255), (255, 0, 0)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene(np.random.default_rng(7), (-30.0, -30.0, 30.0, 30.0))


@pytest.fixture(scope="module")
def texture(scene):
    return scene.ground_texture()


@pytest.fixture(scope="module")
def pose(scene):
    """A robot pose in the middle of a sidewalk block, near the world origin."""
    p = scene.period_m
    centre = scene.road_width_m + scene.curb_width_m + (p - scene.road_width_m - 2 * scene.curb_width_m) / 2
    x, y = ((np.array(scene.road_offset_xy_m) + centre + p / 2) % p) - p / 2
    return float(x), float(y), YAW


def _ahead(pose, forward_m, left_m):
    x, y, yaw = pose
    return (
        x + forward_m * math.cos(yaw) - left_m * math.sin(yaw),
        y + forward_m * math.sin(yaw) + left_m * math.cos(yaw),
    )


def _lens_xy(pose, mount):
    return np.array(_ahead(pose, mount.x_m, mount.y_m))


def _marker_posts(pose, mount):
    lens = _lens_xy(pose, mount)
    red = np.array(_ahead(pose, 2.0, -1.0))
    yellow = lens + 2.0 * (red - lens)  # straight behind the red post, seen from the lens
    return (
        Post(*_ahead(pose, 2.5, 0.3), 0.06, 0.8, MAGENTA),
        Post(*_ahead(pose, -2.5, 0.0), 0.08, 1.2, CYAN),
        Post(*red, 0.08, 1.5, RED),
        Post(*yellow, 0.3, 1.5, YELLOW),
    )


def _mask(image, bgr):
    """Pixels of an object drawn in a pure colour: shading and lighting keep its zero channels zero."""
    want = np.array(bgr) > 0
    img = image.astype(int)
    return np.all(np.where(want, img > 30, img < 3), axis=2)


@pytest.fixture(scope="module", params=list(RIGS))
def rig(request, scene, texture, pose):
    """A camera with the marker posts (and no other objects) in the scene."""
    camera, mount, max_range_m = RIGS[request.param]
    markers = dataclasses.replace(scene, posts=_marker_posts(pose, mount), pedestrians=())
    return dict(
        name=request.param,
        camera=camera,
        mount=mount,
        max_range_m=max_range_m,
        renderer=Renderer(camera, mount, markers, texture),
    )


def test_make_scene_is_deterministic(scene):
    assert make_scene(np.random.default_rng(7), (-30.0, -30.0, 30.0, 30.0)) == scene
    assert make_scene(np.random.default_rng(8), (-30.0, -30.0, 30.0, 30.0)) != scene
    assert scene.posts and scene.pedestrians
    xmin, ymin, xmax, ymax = scene.bounds_xy
    assert all(xmin <= p.x_m <= xmax and ymin <= p.y_m <= ymax for p in scene.posts)


def test_render_is_deterministic(scene, texture, pose):
    camera, mount, _ = RIGS["fisheye"]
    first = Renderer(camera, mount, scene, texture)
    image = first.render(*pose, T_S)
    assert image.shape == (camera.height, camera.width, 3) and image.dtype == np.uint8
    assert first.render(*pose, T_S).tobytes() == image.tobytes()
    assert Renderer(camera, mount, scene).render(*pose, T_S).tobytes() == image.tobytes()


class _EveryBlock(Renderer):
    """Ray-casts every object against every pixel block: the reference for the block culling."""

    def _blocks_seeing(self, az, half_width, el_lo, el_hi):
        n_blocks = self._blocks.pixels.shape[0]
        return np.repeat(np.arange(len(az)), n_blocks), np.tile(np.arange(n_blocks), len(az))


@pytest.mark.parametrize("name", ["fisheye", "dual"])
def test_object_culling_loses_no_pixel(scene, texture, pose, name):
    camera, mount, _ = RIGS[name]
    camera = camera.scaled(0.25) if name == "dual" else camera
    fast, reference = Renderer(camera, mount, scene, texture), _EveryBlock(camera, mount, scene, texture)
    empty = Renderer(camera, mount, dataclasses.replace(scene, posts=(), pedestrians=()), texture)
    for k in range(2):
        args = (pose[0] + 3.1 * k, pose[1] - 2.3 * k, pose[2] + 1.7 * k, T_S + 4.0 * k)
        image = fast.render(*args)
        assert image.tobytes() == reference.render(*args).tobytes()
        assert (image != empty.render(*args)).any(axis=2).mean() > 0.005  # objects were drawn


def test_post_edges_land_where_projected(rig, pose):
    renderer = rig["renderer"]
    image = renderer.render(*pose, T_S)
    post = renderer.scene.posts[0]
    mask = _mask(image, MAGENTA)
    # The lowest image point of the post is on its bottom rim, the highest on its top rim.
    angle = np.linspace(-math.pi, math.pi, 3600)
    rim_xy = np.column_stack([post.x_m + post.radius_m * np.cos(angle), post.y_m + post.radius_m * np.sin(angle)])
    for z_m, pick, edge in ((0.0, np.argmax, np.max), (post.height_m, np.argmin, np.min)):
        uv, valid = renderer.project_world_points(np.column_stack([rim_xy, np.full(len(angle), z_m)]), *pose)
        assert valid.all()
        u, v = uv[pick(uv[:, 1])]
        rows = np.flatnonzero(mask[:, round(u)])
        assert abs(edge(rows) - v) <= 1.0
    axis_uv, valid = renderer.project_world_points(np.array([[post.x_m, post.y_m, post.height_m / 2]]), *pose)
    assert valid.all()
    row = mask[round(axis_uv[0, 1])]
    cols = np.flatnonzero(row)
    assert abs((cols.min() + cols.max()) / 2 - axis_uv[0, 0]) <= 1.0
    assert cols.max() - cols.min() + 1 == row.sum()  # one blob


def test_nearest_object_wins(rig, pose):
    renderer = rig["renderer"]
    red, yellow = renderer.scene.posts[2:4]
    uv, valid = renderer.project_world_points(np.array([[red.x_m, red.y_m, 0.75]]), *pose)
    assert valid.all()
    image = renderer.render(*pose, T_S)
    u, v = np.rint(uv[0]).astype(int)
    assert _mask(image, RED)[v, u]
    assert _mask(image, YELLOW)[v - 3 : v + 4].any()  # the far post shows around the near one


def test_post_behind_the_robot(rig, pose):
    """Only the dual fisheye's back lens sees behind the robot."""
    renderer = rig["renderer"]
    back = renderer.scene.posts[1]
    uv, valid = renderer.project_world_points(np.array([[back.x_m, back.y_m, 0.6]]), *pose)
    cyan = _mask(renderer.render(*pose, T_S), CYAN)
    if rig["name"] == "dual":
        u, v = np.rint(uv[0]).astype(int)
        assert valid.all() and u >= renderer.camera.width // 2 and cyan[v, u]
    else:
        assert not valid.any() and not cyan.any()


def _normalised(image, scene, t_s):
    """Image brightness with the global lighting gain divided out (channel mean)."""
    return (image / scene.lighting_gain_bgr(t_s)).mean(axis=2)


def _pixel_values(image, uv):
    u, v = np.rint(uv).astype(int).T
    return image[v, u]


def test_tile_joints_are_dark_where_projected(rig, pose, scene):
    renderer = rig["renderer"]
    lens = _lens_xy(pose, rig["mount"])
    tile, (ox, oy) = scene.tile_m, scene.tile_offset_xy_m
    k = np.arange(-3, 4)
    along = np.arange(-4.0, 4.0, 0.02)
    kx = np.round((lens[0] - ox) / tile) + k
    ky = np.round((lens[1] - oy) / tile) + k
    on_x = np.stack(np.broadcast_arrays((ox + kx * tile)[:, None], lens[1] + along), -1).reshape(-1, 2)
    on_y = np.stack(np.broadcast_arrays(lens[0] + along, (oy + ky * tile)[:, None]), -1).reshape(-1, 2)
    joints = np.concatenate([on_x, on_y])
    offsets = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 11), np.linspace(-0.5, 0.5, 11)), -1).reshape(-1, 2)
    centres = np.stack(np.meshgrid(ox + (kx + 0.5) * tile, oy + (ky + 0.5) * tile), -1).reshape(-1, 1, 2)
    middles = (centres + offsets).reshape(-1, 2)

    def visible(xy, material):
        dist = np.hypot(*(xy - lens).T)
        keep = scene.ground_material(xy[:, 0], xy[:, 1]) == material
        keep &= (dist > 0.3) & (dist < rig["max_range_m"])
        uv, valid = renderer.project_world_points(np.column_stack([xy[keep], np.zeros(keep.sum())]), *pose)
        return uv[valid]

    image = renderer.render(*pose, T_S)
    on_posts = np.any([_mask(image, bgr) for bgr in (MAGENTA, CYAN, RED, YELLOW)], axis=0)
    lum = np.where(on_posts, np.nan, _normalised(image, scene, T_S))  # ground hidden by a post: skip
    joint_uv, middle_uv = visible(joints, Material.JOINT), visible(middles, Material.SIDEWALK)
    assert len(joint_uv) > 20 and len(middle_uv) > 20
    dark, bright = _pixel_values(lum, joint_uv), _pixel_values(lum, middle_uv)
    dark, bright = dark[~np.isnan(dark)], bright[~np.isnan(bright)]
    assert np.median(dark) < 0.7 * np.median(bright)
    assert np.mean(dark < np.percentile(bright, 1)) > 0.9


def test_ground_is_point_sampled_exactly(scene, texture, pose):
    """Every fine pixel shows the material of the exact world point its ray hits (pinhole rig)."""
    camera, mount, _ = RIGS["pinhole"]
    renderer = Renderer(camera, mount, dataclasses.replace(scene, posts=(), pedestrians=()), texture)
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    rays, valid = camera.unproject(np.stack([u.ravel(), v.ravel()], 1).astype(float))
    T = mount.T_base_optical()
    d = rays @ T[:3, :3].T
    hits = valid & (d[:, 2] < 0)
    t = np.where(hits, -T[2, 3] / np.where(hits, d[:, 2], -1), 0)
    base = T[:2, 3] + t[:, None] * d[:, :2]
    x, y, yaw = pose
    wx = x + math.cos(yaw) * base[:, 0] - math.sin(yaw) * base[:, 1]
    wy = y + math.sin(yaw) * base[:, 0] + math.cos(yaw) * base[:, 1]
    gx, gy = (np.gradient(a.reshape(camera.height, camera.width)) for a in (wx, wy))
    footprint = np.sqrt(np.abs(gx[1] * gy[0] - gx[0] * gy[1])).ravel()
    material = scene.ground_material(wx, wy)
    eps = 1e-4  # skip points within float rounding of a material edge
    steady = np.all(
        [scene.ground_material(wx + a, wy + b) == material for a, b in ((eps, 0), (-eps, 0), (0, eps), (0, -eps))],
        axis=0,
    )
    fine = hits & steady & (footprint < 0.7 * scene.texel_m)  # such pixels read the full-detail texture
    lum = _normalised(renderer.render(*pose, T_S), scene, T_S).ravel()
    joint, sidewalk = fine & (material == Material.JOINT), fine & (material == Material.SIDEWALK)
    assert joint.sum() > 200 and sidewalk.sum() > 10000
    assert lum[joint].max() < 112 < lum[sidewalk].min()


def test_sky_and_distant_ground(rig, pose, scene, texture):
    renderer, camera, mount = rig["renderer"], rig["camera"], rig["mount"]
    lens = _lens_xy(pose, mount)
    heading = np.array([math.cos(YAW), math.sin(YAW)])
    sky_point = [*(lens + 100 * heading), mount.z_m + 100 * math.tan(math.radians(8))]
    horizon_point = [*(lens + 1e5 * heading), 0.0]
    uv, valid = renderer.project_world_points(np.array([sky_point, horizon_point]), *pose)
    assert valid.all()
    # The first pixel below the horizon sees the farthest ground, which has faded to the mean colour.
    u, v = np.rint(uv[1]).astype(int)
    rays, _ = camera.unproject(np.array([[u, v], [u, v + 1]], dtype=float))
    below = (rays @ mount.T_base_optical()[:3, :3].T)[:, 2] < 0
    uv[1] = (u, v if below[0] else v + 1)
    image = renderer.render(*pose, T_S).astype(float)
    sky, ground = _pixel_values(image, uv)
    assert sky[0] > sky[2] + 20  # blue sky
    mean_bgr = texture.reshape(-1, 3).mean(axis=0) * scene.lighting_gain_bgr(T_S)
    np.testing.assert_allclose(ground, mean_bgr, atol=1.0)


def test_pedestrians_move_and_stay_in_bounds(scene, texture, pose):
    xmin, ymin, xmax, ymax = scene.bounds_xy
    times = np.linspace(0.0, 600.0, 2401)
    track = np.stack([scene.pedestrian_xy(t) for t in times])  # (T, n, 2)
    half = np.array([(q.length_m / 2, q.width_m / 2) for q in scene.pedestrians])
    assert (track >= np.array([xmin, ymin]) + half - 1e-9).all()
    assert (track <= np.array([xmax, ymax]) - half + 1e-9).all()
    speed = np.hypot(*np.moveaxis(np.diff(track, axis=0), -1, 0)) / np.diff(times)[:, None]
    assert speed.max() <= max(np.hypot(q.vx_mps, q.vy_mps) for q in scene.pedestrians) + 1e-9

    camera, mount, _ = RIGS["fisheye"]
    start = _ahead(pose, 3.0, 1.5)
    walker = Pedestrian(*start, 0.0, -1.0, 0.45, 0.4, 1.7, BLUE)
    solo = dataclasses.replace(scene, posts=(), pedestrians=(walker,))
    renderer = Renderer(camera, mount, solo, texture)
    for t_s in (0.0, 1.5):
        centre = [*solo.pedestrian_xy(t_s)[0], 1.2]
        uv, valid = renderer.project_world_points(np.array([centre]), *pose)
        u, v = np.rint(uv[0]).astype(int)
        assert valid.all() and _mask(renderer.render(*pose, t_s), BLUE)[v, u]


def test_lighting_changes_slowly(scene):
    times = np.arange(0.0, 300.0, 0.05)
    gains = np.stack([scene.lighting_gain_bgr(t) for t in times])
    assert np.abs(np.diff(gains, axis=0)).max() < 0.002  # per 20 Hz frame
    assert np.ptp(gains[:, 1]) > 0.05
    assert (gains > 0.5).all() and (gains < 1.2).all()


def test_ground_texture_matches_the_layout(scene, texture):
    rng = np.random.default_rng(5)
    xy = rng.uniform(-100, 100, (20000, 2))
    material = scene.ground_material(xy[:, 0], xy[:, 1])
    n = scene.texture_size
    col, row = (np.floor(xy / scene.texel_m).astype(int) % n).T
    lum = texture[row, col].mean(axis=1)
    assert set(np.unique(material)) == set(Material)
    assert lum[material == Material.JOINT].max() < 100 < lum[material == Material.SIDEWALK].min()
    assert lum[material == Material.ROAD].mean() < lum[material == Material.CURB].mean()
    grass = texture[row, col][material == Material.GRASS].astype(int)
    assert (grass[:, 1] > grass[:, 0]).all() and (grass[:, 1] > grass[:, 2]).all()


def test_scene_rejects_layout_off_the_texel_grid(scene):
    with pytest.raises(ValueError):
        dataclasses.replace(scene, joint_width_m=0.025)
    with pytest.raises(ValueError):
        dataclasses.replace(scene, tile_m=1.5)
