"""Render what a robot-mounted camera sees in a synthetic Scene.

Frames: world (REP-103, z up, ground z = 0) -> robot base at pose (x_m, y_m, yaw_rad) on the ground ->
camera optical frame via ``CameraMount.T_base_optical()`` -> pixels via the camera model. Pixel
(row i, column j) shows the scene along the ray of pixel centre (u, v) = (j, i), point-sampled, so a
world point appears exactly where ``Renderer.project_world_points`` puts it.

How it stays fast: the robot only translates and yaws on flat ground, so every pixel's ray, and
where it meets the ground in the ROBOT frame, is fixed per camera and precomputed. A frame is then a
2D rigid transform of those ground points plus texture lookups (cv2.remap), a static sky, and ray
casts against objects only inside the pixel blocks whose rays can reach each object.

Ground anti-aliasing: each pixel's ground footprint is fixed too, so each pixel reads one mip level
of the ground texture chosen from it (stochastically dithered between the two nearest levels to hide
level seams). Level 0 is read nearest-neighbour, which reproduces texel-aligned edges exactly;
coarser levels bilinearly. Pixels whose footprint exceeds the coarsest level get the mean ground
colour, so distant ground fades to it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

from fleetdata.pipeline.sample_data.scene import Scene
from fleetdata.pipeline.video.camera import CameraModel, CameraMount

_LOD_MAX = 7  # coarsest mip level (texel 2**7 * texel_m); beyond it the mean colour
_COMPACT_WIDTH = 2048  # row length of the packed per-level ground buffers
_BLOCK_PX = 8  # side of the pixel blocks used to find which pixels can see an object
_SUPER = 8  # blocks per side of a superblock, the coarse level of that search
_PAIRS_PER_CHUNK = 2048  # (object, block) pairs ray-cast at once
_UNPROJECT_PIXELS = 1 << 18  # pixels unprojected at once while precomputing
_MAX_TEXTURE_PX = 32000  # cv2.remap handles source coordinates below 2**15
_AMBIENT = 0.45  # object shading: ambient share, the rest is Lambertian sunlight
_LEG_FRACTION = 0.45  # lower part of a pedestrian box, drawn darker (trousers)
_LEG_SHADE = 0.55


@dataclass(frozen=True)
class _GroundLevel:
    """One mip level: the pixels that read it and the (padded, periodic) texture they read."""

    texture: np.ndarray  # (n + 2 pad, n + 2 pad, 3) uint8; texel [pad + j, pad + i] <-> world square (i, j)
    texel_m: float
    pad_texels: int
    robot_xy: np.ndarray  # (rows, _COMPACT_WIDTH, 2) float32 ground points in the robot frame, packed
    row0: int  # first row of this level in the packed colour buffer
    interpolation: int


def _rot_z(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pixel_rays(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (H*W, 3) in the optical frame of every pixel centre, raster order, and validity.
    Done in bands of rows to bound the memory of the iterative inverse."""
    w, h = camera.width, camera.height
    u = np.arange(w, dtype=np.float64)
    rows = max(1, _UNPROJECT_PIXELS // w)
    parts = [
        camera.unproject(
            np.stack(np.broadcast_arrays(u, np.arange(r, min(h, r + rows))[:, None]), axis=-1).reshape(-1, 2)
        )
        for r in range(0, h, rows)
    ]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _smooth_side_diff(g: np.ndarray, axis: int) -> np.ndarray:
    """Per-pixel derivative of the (H, W, 2) ground map along an axis: the shorter of the forward and
    backward differences, so image borders, the horizon and lens seams use their smooth side (inf
    where neither side exists)."""
    d = np.diff(g, axis=axis)
    norm = np.linalg.norm(d, axis=-1)
    norm = np.where(np.isfinite(norm), norm, np.inf)
    pad_end = [(0, 0)] * 3
    pad_start = [(0, 0)] * 3
    pad_end[axis], pad_start[axis] = (0, 1), (1, 0)
    fwd = np.pad(d, pad_end, constant_values=np.inf)
    bwd = np.pad(d, pad_start, constant_values=np.inf)
    n_fwd = np.pad(norm, pad_end[:2], constant_values=np.inf)
    n_bwd = np.pad(norm, pad_start[:2], constant_values=np.inf)
    return np.where((n_fwd <= n_bwd)[..., None], fwd, bwd)


def _ground_footprint_m(ground_xy: np.ndarray) -> np.ndarray:
    """(H, W) side of the ground area one pixel covers, sqrt(|det d(ground)/d(pixel)|), metres."""
    du = _smooth_side_diff(ground_xy, axis=1)
    dv = _smooth_side_diff(ground_xy, axis=0)
    with np.errstate(invalid="ignore"):
        area = np.abs(du[..., 0] * dv[..., 1] - du[..., 1] * dv[..., 0])
    return np.sqrt(np.where(np.isfinite(area), area, np.inf))


def _mip_pyramid(texture: np.ndarray, levels: int) -> list[np.ndarray]:
    """Box-filtered halvings of a periodic texture (exact 2x2 means keep the period)."""
    pyramid = [texture]
    for _ in range(levels):
        n = pyramid[-1].shape[0] // 2
        pyramid.append(cv2.resize(pyramid[-1], (n, n), interpolation=cv2.INTER_AREA))
    return pyramid


def _pack_levels(
    pyramid: list[np.ndarray], level: np.ndarray, ground_xy: np.ndarray, texel_m: float
) -> tuple[list[_GroundLevel], np.ndarray]:
    """Group the pixels by mip level and pack each group's robot-frame ground points into rows of
    _COMPACT_WIDTH. Returns the levels and the (H*W, 2) int16 gather map from each pixel to its
    packed colour (-1 for pixels that read no level)."""
    levels: list[_GroundLevel] = []
    gather = np.full((level.size, 2), -1, dtype=np.int16)
    row0 = 0
    for lod, tex in enumerate(pyramid):
        idx = np.flatnonzero(level == lod)
        if idx.size == 0:
            continue
        lod_texel_m = texel_m * 2**lod
        # Padding covers every point the pixels can reach from a pose folded into one period.
        pad = math.ceil(float(np.linalg.norm(ground_xy[idx], axis=1).max()) / lod_texel_m) + 2
        if tex.shape[0] + 2 * pad > _MAX_TEXTURE_PX:
            raise ValueError(f"mip level {lod} would need a {tex.shape[0] + 2 * pad}px texture")
        rows = -(-idx.size // _COMPACT_WIDTH)
        packed = np.zeros((rows * _COMPACT_WIDTH, 2), dtype=np.float32)
        packed[: idx.size] = ground_xy[idx]
        k = np.arange(idx.size)
        gather[idx, 0] = k % _COMPACT_WIDTH
        gather[idx, 1] = row0 + k // _COMPACT_WIDTH
        levels.append(
            _GroundLevel(
                texture=np.pad(tex, ((pad, pad), (pad, pad), (0, 0)), mode="wrap"),
                texel_m=lod_texel_m,
                pad_texels=pad,
                robot_xy=packed.reshape(rows, _COMPACT_WIDTH, 2),
                row0=row0,
                interpolation=cv2.INTER_NEAREST if lod == 0 else cv2.INTER_LINEAR,
            )
        )
        row0 += rows
    return levels, gather


def _wrap_rad(a: np.ndarray) -> np.ndarray:
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True)
class _Cones:
    """Per group of base-frame rays: an azimuth interval and an elevation interval holding them all
    (1e-5 rad margins). Groups without rays have an empty elevation interval and match nothing."""

    azimuth_cos: np.ndarray  # (n,) cos and sin of the azimuth interval centre
    azimuth_sin: np.ndarray
    half_width_cos: np.ndarray  # (n,) cos and sin of its half width (<= pi/2)
    half_width_sin: np.ndarray
    full_turn: np.ndarray  # (n,) bool: the group may hold any azimuth
    elevation_lo_rad: np.ndarray  # (n,)
    elevation_hi_rad: np.ndarray

    def take(self, index: np.ndarray) -> _Cones:
        return _Cones(*(getattr(self, f.name)[index] for f in fields(self)))

    def overlapping(self, az: np.ndarray, half_width: np.ndarray, el_lo: np.ndarray, el_hi: np.ndarray) -> np.ndarray:
        """Whether object angular extents (see _angular_extent) meet the groups' cones, with numpy
        broadcasting between object and group arrays: (n, 1) object arrays give an (n, groups) table,
        arrays matching the groups give one answer per (object, group) pair."""
        # |wrap(a_g - a_o)| <= w_g + w_o  <=>  cos(a_g - a_o) >= cos(w_g + w_o) while w_g + w_o <= pi;
        # both cosines expand into products of group and object terms. float64: near cos = 1,
        # float32 would blur the test by more than the margins.
        cos_delta = np.cos(az) * self.azimuth_cos + np.sin(az) * self.azimuth_sin
        cos_sum = np.cos(half_width) * self.half_width_cos - np.sin(half_width) * self.half_width_sin
        azimuth_ok = (cos_delta >= cos_sum) | self.full_turn | (half_width >= np.pi / 2)
        return azimuth_ok & (self.elevation_lo_rad <= el_hi) & (self.elevation_hi_rad >= el_lo)


def _cones(d: np.ndarray, ok: np.ndarray) -> _Cones:
    """Cones of the groups of unit rays d (n, k, 3) where ok (n, k); float64 results. Computed in
    bands of groups to bound the temporaries."""
    step = max(1, _UNPROJECT_PIXELS // d.shape[1])
    parts = [_cone_arrays(d[i : i + step], ok[i : i + step]) for i in range(0, d.shape[0], step)]
    return _Cones(*(np.concatenate(column) for column in zip(*parts)))


def _cone_arrays(d: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, ...]:
    horizontal = np.hypot(d[..., 0], d[..., 1])
    unit = np.where(ok[..., None], d[..., :2] / np.maximum(horizontal, 1e-12)[..., None], 0.0)
    mean = unit.sum(axis=1, dtype=np.float64)
    centre = np.arctan2(mean[:, 1], mean[:, 0])
    offset = np.abs(_wrap_rad(np.arctan2(d[..., 1], d[..., 0]) - centre[:, None]))
    spread = np.where(ok, offset, 0.0).max(axis=1)
    # Near-vertical rays, or rays spread over more than a half turn (around the zenith or nadir),
    # may come with any azimuth.
    full_turn = (ok & (horizontal < 1e-6)).any(axis=1) | (spread + 1e-5 > np.pi / 2)
    half_width = np.where(full_turn, np.pi / 2, spread + 1e-5)
    elevation = np.arcsin(np.clip(d[..., 2], -1.0, 1.0)).astype(np.float64)
    lo = np.where(ok, elevation, np.inf).min(axis=1) - 1e-5
    hi = np.where(ok, elevation, -np.inf).max(axis=1) + 1e-5
    return np.cos(centre), np.sin(centre), np.cos(half_width), np.sin(half_width), full_turn, lo, hi


@dataclass(frozen=True)
class _Blocks:
    """The image cut into _BLOCK_PX-square blocks (plus one empty block at the end), grouped in
    _SUPER x _SUPER superblocks, for finding the pixels that may see an object: superblocks are tested
    first, then the blocks inside the matching ones."""

    pixels: np.ndarray  # (nb + 1, B*B) int32 flat pixel indices; H*W (a sentinel) for padding/invalid
    dx: np.ndarray  # (nb + 1, B*B) float32 base-frame ray components; dy, dz alike
    dy: np.ndarray
    dz: np.ndarray
    cones: _Cones  # (nb + 1)
    children: np.ndarray  # (ns, _SUPER**2) block indices of each superblock (nb: the empty block)
    super_cones: _Cones  # (ns)


def _tiles(index: np.ndarray, size: int, fill: int) -> np.ndarray:
    """Cut a 2D index array into size x size tiles (padded with fill): (n_tiles, size*size)."""
    rows, cols = -(-index.shape[0] // size), -(-index.shape[1] // size)
    padded = np.full((rows * size, cols * size), fill, dtype=index.dtype)
    padded[: index.shape[0], : index.shape[1]] = index
    return padded.reshape(rows, size, cols, size).transpose(0, 2, 1, 3).reshape(rows * cols, size * size)


def _make_blocks(rays: np.ndarray, valid: np.ndarray, height: int, width: int) -> _Blocks:
    b, sentinel = _BLOCK_PX, height * width
    index = np.where(valid, np.arange(sentinel), sentinel).reshape(height, width)
    pixels = _tiles(index, b, sentinel)
    n_blocks = pixels.shape[0]
    pixels = np.concatenate([pixels, np.full((1, b * b), sentinel)])
    # float32 rays: the ones the objects are ray-cast with, so the cones hold exactly those.
    padded = np.concatenate([rays, [(0.0, 0.0, 1.0)]]).astype(np.float32)
    d = padded[pixels]
    block_grid = np.arange(n_blocks).reshape(-(-height // b), -(-width // b))
    children = _tiles(block_grid, _SUPER, n_blocks)
    super_pixels = pixels[children].reshape(children.shape[0], -1)
    return _Blocks(
        pixels.astype(np.int32),
        d[..., 0].copy(),
        d[..., 1].copy(),
        d[..., 2].copy(),
        _cones(d, pixels < sentinel),
        children,
        _cones(padded[super_pixels], super_pixels < sentinel),
    )


def _finest_pixel_rad(rays: np.ndarray, valid: np.ndarray, height: int, width: int) -> float:
    """Smallest angle between the rays of horizontally or vertically adjacent valid pixels."""
    grid = rays.reshape(height, width, 3)
    ok = valid.reshape(height, width)
    cosines = [
        np.einsum("ijc,ijc->ij", grid[:, 1:], grid[:, :-1])[ok[:, 1:] & ok[:, :-1]],
        np.einsum("ijc,ijc->ij", grid[1:], grid[:-1])[ok[1:] & ok[:-1]],
    ]
    largest = max((float(c.max()) for c in cosines if c.size), default=1.0)
    return math.acos(min(largest, 1.0))


def _angular_extent(
    rel_xy: np.ndarray, radius: np.ndarray, z_top: np.ndarray, oz: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth centre, half width and elevation range that contain vertical cylinders (axis at rel_xy
    from the lens, radius, z in [0, z_top]) seen from a lens at height oz. Radians, (n,) each."""
    rho = np.hypot(rel_xy[:, 0], rel_xy[:, 1])
    inside = rho <= radius * 1.001 + 1e-6
    near, far = np.maximum(rho - radius, 1e-9), rho + radius
    dz_lo, dz_hi = -oz, z_top - oz
    lo = np.arctan2(dz_lo, np.where(dz_lo < 0, near, far))
    hi = np.arctan2(dz_hi, np.where(dz_hi > 0, near, far))
    half_width = np.arcsin(np.clip(radius / np.where(inside, 1.0, rho), 0.0, 1.0)) + 1e-5
    return (
        np.arctan2(rel_xy[:, 1], rel_xy[:, 0]),
        np.where(inside, np.pi, half_width),
        np.where(inside, -np.pi / 2, lo - 1e-5),
        np.where(inside, np.pi / 2, hi + 1e-5),
    )


def _cylinder_hits(
    d: tuple[np.ndarray, np.ndarray, np.ndarray],
    qx: np.ndarray,
    qy: np.ndarray,
    oz: float,
    radius: np.ndarray,
    height: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """First entry of rays from (0, 0, oz) along unit d = (dx, dy, dz) into vertical cylinders with
    axis at (qx, qy), z in [0, height] (all per ray): distance t (inf for a miss, or from inside) and
    whether the entry is through the top cap."""
    dx, dy, dz = d
    a = dx * dx + dy * dy
    b = dx * qx + dy * qy
    c = qx * qx + qy * qy - radius * radius
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (b - np.sqrt(disc)) / a
        z = oz + t_side * dz
        t = np.where((disc >= 0) & (t_side > 0) & (z >= 0) & (z <= height), t_side, np.inf)
        t_cap = (height - oz) / dz  # the top cap, seen from above
        cx, cy = t_cap * dx - qx, t_cap * dy - qy
    cap = (oz > height) & (dz < 0) & (cx * cx + cy * cy <= radius * radius) & (t_cap < t)
    return np.where(cap, t_cap, t), cap


def _box_hits(
    d: tuple[np.ndarray, np.ndarray, np.ndarray], lo: tuple[np.ndarray, ...], hi: tuple[np.ndarray, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """First entry of rays from the origin along d = (dx, dy, dz) into axis-aligned boxes [lo, hi]
    (per ray): distance t (inf for a miss, or when the origin is inside) and the entry face's axis."""
    shape = np.broadcast_shapes(d[0].shape, lo[0].shape)
    t_near = np.full(shape, -np.inf, dtype=np.float32)
    t_far = np.full(shape, np.inf, dtype=np.float32)
    axis = np.zeros(shape, dtype=np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            t1, t2 = lo[k] / d[k], hi[k] / d[k]
            entry = np.fmin(t1, t2)
            axis = np.where(entry > t_near, np.int8(k), axis)
            t_near = np.fmax(t_near, entry)
            t_far = np.fmin(t_far, np.fmax(t1, t2))
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf), axis


def _lambert(cos_sun: np.ndarray) -> np.ndarray:
    return _AMBIENT + (1 - _AMBIENT) * np.maximum(cos_sun, 0.0)


@dataclass(frozen=True)
class _Objects:
    """Posts then pedestrians as float32 arrays. q is the centre relative to the lens in the
    world-aligned frame, filled in per frame."""

    qx: np.ndarray  # (n,)
    qy: np.ndarray
    half_x: np.ndarray  # posts: radius; pedestrians: half length and half width
    half_y: np.ndarray
    height: np.ndarray
    bgr: np.ndarray  # (n, 3)

    def take(self, index: np.ndarray) -> _Objects:
        return _Objects(*(getattr(self, f.name)[index] for f in fields(self)))


def _object_table(scene: Scene) -> _Objects:
    posts, peds = scene.posts, scene.pedestrians
    n = len(posts) + len(peds)
    return _Objects(
        qx=np.zeros(n, np.float32),
        qy=np.zeros(n, np.float32),
        half_x=np.array([p.radius_m for p in posts] + [q.length_m / 2 for q in peds], np.float32),
        half_y=np.array([p.radius_m for p in posts] + [q.width_m / 2 for q in peds], np.float32),
        height=np.array([p.height_m for p in posts] + [q.height_m for q in peds], np.float32),
        bgr=np.array([p.colour_bgr for p in posts] + [q.colour_bgr for q in peds], np.float32).reshape(-1, 3),
    )


def _post_fragments(
    d: tuple[np.ndarray, np.ndarray, np.ndarray], posts: _Objects, oz: float, sun: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rays d (each (n, k)) from the lens at height oz against posts (one per row, parameters (n,)):
    hit distance (inf for a miss) and shading factor, (n, k) each."""
    qx, qy, radius, height = (a[:, None] for a in (posts.qx, posts.qy, posts.half_x, posts.height))
    t, cap = _cylinder_hits(d, qx, qy, oz, radius, height)
    at = np.where(np.isfinite(t), t, 0.0)  # misses get some finite, unused shade
    side = ((at * d[0] - qx) * sun[0] + (at * d[1] - qy) * sun[1]) / radius
    return t, _lambert(np.where(cap, sun[2], side))


def _pedestrian_fragments(
    d: tuple[np.ndarray, np.ndarray, np.ndarray], peds: _Objects, oz: float, sun: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """As _post_fragments for pedestrian boxes; their lower part (legs) is darker."""
    qx, qy, hx, hy, height = (a[:, None] for a in (peds.qx, peds.qy, peds.half_x, peds.half_y, peds.height))
    t, axis = _box_hits(d, (qx - hx, qy - hy, np.full_like(qx, -oz)), (qx + hx, qy + hy, height - oz))
    facing = -np.sign(np.choose(axis, d)) * sun[axis]
    legs = oz + np.where(np.isfinite(t), t, 0.0) * d[2] < _LEG_FRACTION * height
    return t, _lambert(facing) * np.where(legs, _LEG_SHADE, 1.0)


def _ground_lookup(
    ground_xy: np.ndarray, texture: np.ndarray, texel_m: float
) -> tuple[list[_GroundLevel], tuple[int, int], np.ndarray]:
    """From the (H, W, 2) robot-frame ground point of each pixel (NaN: none): the mip levels, the
    band of image rows holding textured ground and the int16 gather map of that band."""
    h, w = ground_xy.shape[:2]
    footprint = _ground_footprint_m(ground_xy.astype(np.float32)).ravel()  # float32: mm suffice
    n = texture.shape[0]
    levels = min(_LOD_MAX, (n & -n).bit_length() - 1)  # halvings that keep the period exact
    dither = np.random.default_rng(0).random(h * w, dtype=np.float32)  # static: same level every frame
    with np.errstate(divide="ignore", invalid="ignore"):
        level = np.floor(np.log2(footprint / np.float32(texel_m)) + dither)
    level = np.where(np.isfinite(level), np.maximum(level, 0), levels + 1).astype(np.int16)
    packed, gather = _pack_levels(_mip_pyramid(texture, levels), level, ground_xy.reshape(-1, 2), texel_m)
    textured_rows = np.flatnonzero((level <= levels).reshape(h, w).any(axis=1))
    band = (int(textured_rows[0]), int(textured_rows[-1]) + 1) if textured_rows.size else (0, 0)
    return packed, band, gather.reshape(h, w, 2)[band[0] : band[1]].copy()


def _background_bgr(ray_z: np.ndarray, ground: np.ndarray, texture: np.ndarray, scene: Scene) -> np.ndarray:
    """(N, 3) uint8 static colours: a sky gradient by elevation (ray_z = sine of it, base frame), and
    for ground pixels the mean ground colour (what pixels reading no mip level keep)."""
    up = (np.clip(ray_z, 0.0, 1.0) ** 0.6).astype(np.float32)[:, None]
    horizon = np.asarray(scene.sky_horizon_bgr, dtype=np.float32)
    sky = horizon + up * (np.asarray(scene.sky_zenith_bgr, dtype=np.float32) - horizon)
    far_bgr = texture.reshape(-1, 3).mean(axis=0).astype(np.float32)
    return np.rint(np.where(ground[:, None], far_bgr, sky)).astype(np.uint8)


class Renderer:
    """Renders ``scene`` through ``camera`` mounted on the robot at ``mount``.

    All per-camera work happens here, once; ``render`` does not modify the instance, so a Renderer
    may be shared. ``ground_texture`` may pass a precomputed ``scene.ground_texture()`` (it must be
    that scene's) so several cameras of one scene build it once.
    """

    def __init__(
        self, camera: CameraModel, mount: CameraMount, scene: Scene, ground_texture: np.ndarray | None = None
    ) -> None:
        self.camera, self.mount, self.scene = camera, mount, scene
        h, w = camera.height, camera.width
        T = mount.T_base_optical()
        self._R_base_optical = T[:3, :3]
        self._origin = T[:3, 3]
        rays_opt, valid = _pixel_rays(camera)
        rays = rays_opt @ self._R_base_optical.T
        del rays_opt
        self._blocks = _make_blocks(rays, valid, h, w)
        self._pixel_rad = _finest_pixel_rad(rays, valid, h, w)
        self._post_xy = np.array([(p.x_m, p.y_m) for p in scene.posts]).reshape(-1, 2)
        self._n_posts = len(scene.posts)
        self._objects = _object_table(scene)
        # Objects as vertical cylinders for culling: posts exactly, pedestrian boxes circumscribed.
        is_post = np.arange(self._objects.height.size) < self._n_posts
        half_x, half_y = self._objects.half_x.astype(np.float64), self._objects.half_y.astype(np.float64)
        self._bounding_radius = np.where(is_post, half_x, np.hypot(half_x, half_y))

        oz = self._origin[2]
        hits = valid & (rays[:, 2] < 0) & (oz > 0)
        t_hit = np.where(hits, -oz / np.where(hits, rays[:, 2], -1.0), 0.0)
        ground = np.where(hits[:, None], self._origin[:2] + t_hit[:, None] * rays[:, :2], np.nan)
        texture = scene.ground_texture() if ground_texture is None else ground_texture
        self._levels, self._band, self._gather = _ground_lookup(ground.reshape(h, w, 2), texture, scene.texel_m)
        self._packed_rows = sum(lvl.robot_xy.shape[0] for lvl in self._levels)
        del ground

        # Flat (H*W + 1) buffers: the extra last entry is the sentinel that padding pixels point at.
        self._background = np.zeros((h * w + 1, 3), dtype=np.uint8)
        self._background[:-1] = _background_bgr(rays[:, 2], hits, texture, scene)
        self._background[:-1][~valid] = 0
        self._depth = np.zeros(h * w + 1, dtype=np.float32)
        self._depth[:-1] = np.where(hits, t_hit, np.inf)
        self._depth[:-1][~valid] = 0.0  # nothing is nearer than 0: invalid pixels are never drawn over

    def project_world_points(
        self, points_world: np.ndarray, x_m: float, y_m: float, yaw_rad: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels (N, 2) and validity (camera model's; ignores occlusion) with
        the robot at (x_m, y_m, yaw_rad)."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        base = (p - (x_m, y_m, 0.0)) @ _rot_z(yaw_rad)  # row-vector form of Rz(yaw)^T (p - pose)
        optical = (base - self._origin) @ self._R_base_optical
        return self.camera.project(optical)

    def render(self, x_m: float, y_m: float, yaw_rad: float, t_s: float) -> np.ndarray:
        """(H, W, 3) uint8 BGR image seen with the robot at world pose (x_m, y_m, yaw_rad) at time t_s."""
        h, w = self.camera.height, self.camera.width
        flat = self._background.copy()
        image = flat[: h * w].reshape(h, w, 3)
        if self._packed_rows:
            self._draw_ground(image, x_m, y_m, yaw_rad)
        self._draw_objects(flat, x_m, y_m, yaw_rad, t_s)
        # Global light: a per-channel gain (cv2.transform rounds and saturates).
        return cv2.transform(image, np.diag(self.scene.lighting_gain_bgr(t_s)))

    def _draw_ground(self, image: np.ndarray, x_m: float, y_m: float, yaw_rad: float) -> None:
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        period = self.scene.period_m
        # Fold the pose into one period (float64) so texture coordinates stay small and exact.
        x0, y0 = math.fmod(x_m, period) % period, math.fmod(y_m, period) % period
        packed = np.empty((self._packed_rows, _COMPACT_WIDTH, 3), dtype=np.uint8)
        for lvl in self._levels:
            k = 1.0 / lvl.texel_m
            shift = lvl.pad_texels - 0.5  # texel centres sit at integer map coordinates
            to_texels = np.array([[c * k, -s * k, x0 * k + shift], [s * k, c * k, y0 * k + shift]])
            maps = cv2.transform(lvl.robot_xy, to_texels)
            rows = lvl.robot_xy.shape[0]
            cv2.remap(
                lvl.texture,
                maps,
                None,
                lvl.interpolation,
                dst=packed[lvl.row0 : lvl.row0 + rows],
                borderMode=cv2.BORDER_REPLICATE,
            )
        r0, r1 = self._band
        cv2.remap(packed, self._gather, None, cv2.INTER_NEAREST, dst=image[r0:r1], borderMode=cv2.BORDER_TRANSPARENT)

    def _draw_objects(self, flat: np.ndarray, x_m: float, y_m: float, yaw_rad: float, t_s: float) -> None:
        """Ray-cast posts and pedestrians into ``flat`` ((H*W + 1, 3) image), nearest hit wins."""
        scene = self.scene
        if not scene.posts and not scene.pedestrians:
            return
        xy = np.concatenate([self._post_xy, scene.pedestrian_xy(t_s)])
        rot = _rot_z(yaw_rad)
        cam = np.array([x_m, y_m, 0.0]) + rot @ self._origin
        oz = float(cam[2])
        rel = xy - cam[:2]  # world-aligned, lens at the origin
        radius = self._bounding_radius
        # Objects narrower than half the finest pixel could only flicker in and out: skip them.
        near = np.maximum(np.hypot(rel[:, 0], rel[:, 1]) - radius, 1e-9)
        candidates = np.flatnonzero(2 * radius >= 0.5 * self._pixel_rad * near)
        height = self._objects.height[candidates].astype(np.float64)
        az, half_width, el_lo, el_hi = _angular_extent(rel[candidates] @ rot[:2, :2], radius[candidates], height, oz)
        owner, block = self._blocks_seeing(az, half_width, el_lo, el_hi)
        if owner.size == 0:
            return
        objects = dataclasses.replace(
            self._objects, qx=rel[:, 0].astype(np.float32), qy=rel[:, 1].astype(np.float32)
        ).take(candidates)
        n_posts = int(np.searchsorted(candidates, self._n_posts))
        el, az_sun = scene.sun_elevation_rad, scene.sun_azimuth_rad
        sun = np.array(
            [math.cos(el) * math.cos(az_sun), math.cos(el) * math.sin(az_sun), math.sin(el)], dtype=np.float32
        )
        c, s = np.float32(rot[0, 0]), np.float32(rot[1, 0])
        blk = self._blocks
        depth = self._depth.copy()
        # Pairs come sorted by object, posts first; chunks bound the memory for large objects.
        for start in range(0, owner.size, _PAIRS_PER_CHUNK):
            o, b = owner[start : start + _PAIRS_PER_CHUNK], block[start : start + _PAIRS_PER_CHUNK]
            bx, by = blk.dx[b], blk.dy[b]
            dx, dy, dz = c * bx - s * by, s * bx + c * by, blk.dz[b]  # (pairs, B*B), base -> world-aligned
            split = int(np.searchsorted(o, n_posts))
            parts = [
                _post_fragments((dx[:split], dy[:split], dz[:split]), objects.take(o[:split]), oz, sun),
                _pedestrian_fragments((dx[split:], dy[split:], dz[split:]), objects.take(o[split:]), oz, sun),
            ]
            t = np.concatenate([p[0] for p in parts]).ravel()
            shade = np.concatenate([p[1] for p in parts]).ravel()
            pix = blk.pixels[b].ravel()
            front = np.flatnonzero(t < depth[pix])
            np.minimum.at(depth, pix[front], t[front])  # depth test between objects sharing a pixel
            won = front[t[front] == depth[pix[front]]]
            bgr = objects.bgr[o[won // blk.pixels.shape[1]]]
            flat[pix[won]] = (bgr * shade[won, None] + 0.5).astype(np.uint8)  # shade <= 1: no overflow

    def _blocks_seeing(
        self, az: np.ndarray, half_width: np.ndarray, el_lo: np.ndarray, el_hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(object, block) index pairs such that the block's rays may hit the object (angular extents
        as from _angular_extent): superblocks first, then the blocks inside matching superblocks."""
        blk = self._blocks
        obj, sup = np.nonzero(
            blk.super_cones.overlapping(az[:, None], half_width[:, None], el_lo[:, None], el_hi[:, None])
        )
        obj = np.repeat(obj, blk.children.shape[1])
        block = blk.children[sup].ravel()
        fine = blk.cones.take(block).overlapping(az[obj], half_width[obj], el_lo[obj], el_hi[obj])
        return obj[fine], block[fine]
