"""Deterministic synthetic sidewalk world for rendering sample camera logs.

Frames and units: world/odom frame, REP-103 (x east/forward, y north/left, z up), metres, seconds,
radians; colours are BGR uint8 triples. The ground is the plane z = 0.

The ground is an infinite city grid, periodic with ``period_m`` along x and y: in every period cell a
road strip runs along x and one along y (dark asphalt with dashed centre markings), each bordered by
curbs; the sidewalk blocks between them are paved with square concrete tiles separated by dark joint
lines (the straight 3D lines used to check undistortion) and hold grass patches. Joint lines are the
world lines x = tile_offset_xy_m[0] + k * tile_m and y = tile_offset_xy_m[1] + k * tile_m, each
joint_width_m wide and centred on the line, drawn on sidewalk only (see ``ground_material``). Every
material edge lies on the ``texel_m`` grid, so a texture with texel_m texels holds the layout exactly.

Objects (vertical cylinder posts, pedestrian boxes) exist inside ``bounds_xy`` only; pedestrians move
linearly and bounce off the bounds. Lighting is a slow global gain/tint of time (passing clouds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum

import cv2
import numpy as np

BGR = tuple[int, int, int]


class Material(IntEnum):
    """Ground material ids (values index ``Scene.material_bgr``)."""

    SIDEWALK = 0
    JOINT = 1
    CURB = 2
    ROAD = 3
    MARKING = 4
    GRASS = 5


# Texture style, indexed by Material: amplitudes of (per-tile shade, 1-texel grain, ~8 cm mottling,
# ~64 cm stains) as relative brightness modulation, and the (min, max) clip of that modulation.
# The clip keeps sidewalk and joints separable by brightness whatever the noise does.
_STYLE: tuple[tuple[tuple[float, float, float, float], tuple[float, float]], ...] = (
    ((0.04, 0.05, 0.04, 0.05), (0.82, 1.18)),  # SIDEWALK
    ((0.0, 0.08, 0.05, 0.0), (0.8, 1.2)),  # JOINT
    ((0.0, 0.04, 0.03, 0.04), (0.85, 1.15)),  # CURB
    ((0.0, 0.12, 0.06, 0.06), (0.6, 1.4)),  # ROAD
    ((0.0, 0.03, 0.02, 0.04), (0.85, 1.1)),  # MARKING
    ((0.0, 0.18, 0.15, 0.10), (0.5, 1.5)),  # GRASS
)


@dataclass(frozen=True)
class Post:
    """Vertical cylinder standing on the ground: axis at (x_m, y_m), from z = 0 to z = height_m."""

    x_m: float
    y_m: float
    radius_m: float
    height_m: float
    colour_bgr: BGR


@dataclass(frozen=True)
class Pedestrian:
    """Axis-aligned box on the ground (length along x, width along y) moving at constant velocity.

    Its centre starts at (start_x_m, start_y_m) at t = 0 and bounces off the scene bounds.
    """

    start_x_m: float
    start_y_m: float
    vx_mps: float
    vy_mps: float
    length_m: float
    width_m: float
    height_m: float
    colour_bgr: BGR


def _bounce(start: np.ndarray, velocity: np.ndarray, lo: np.ndarray, hi: np.ndarray, t_s: float) -> np.ndarray:
    """Position of a point moving at constant velocity, reflected at lo and hi (triangle wave)."""
    span = np.maximum(hi - lo, 1e-9)
    phase = np.mod(np.clip(start, lo, hi) - lo + velocity * t_s, 2 * span)
    return lo + np.where(phase <= span, phase, 2 * span - phase)


def _on_grid(value_m: float, step_m: float) -> bool:
    k = value_m / step_m
    return abs(k - round(k)) < 1e-6


@dataclass(frozen=True)
class Scene:
    """The synthetic world (see the module docstring). Build one with ``make_scene``."""

    bounds_xy: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax), metres
    period_m: float
    texel_m: float
    road_offset_xy_m: tuple[float, float]  # road along y covers x in [ox, ox + width) mod period
    road_width_m: float
    curb_width_m: float
    marking_width_m: float  # centre marking of each road, dashes of dash_m every 2 * dash_m
    dash_m: float
    tile_m: float
    tile_offset_xy_m: tuple[float, float]
    joint_width_m: float
    grass_patches: tuple[tuple[float, float, float, float], ...]  # (x0, y0, size_x, size_y), periodic
    material_bgr: tuple[BGR, ...]  # indexed by Material
    texture_seed: int
    posts: tuple[Post, ...]
    pedestrians: tuple[Pedestrian, ...]
    sky_zenith_bgr: BGR
    sky_horizon_bgr: BGR
    sun_azimuth_rad: float
    sun_elevation_rad: float
    cloud_periods_s: tuple[float, ...]
    cloud_phases_rad: tuple[float, ...]
    cloud_depth: float  # fraction of light removed under full cloud

    def __post_init__(self) -> None:
        lengths = [
            self.period_m,
            self.road_width_m / 2,
            self.curb_width_m,
            self.marking_width_m / 2,
            self.dash_m,
            self.tile_m,
            self.joint_width_m / 2,
            *self.road_offset_xy_m,
            *self.tile_offset_xy_m,
            *(v for patch in self.grass_patches for v in patch),
        ]
        if not all(_on_grid(v, self.texel_m) for v in lengths):
            raise ValueError("ground layout lengths must be multiples of texel_m (half for widths)")
        if not (_on_grid(self.period_m, self.tile_m) and _on_grid(self.period_m, 2 * self.dash_m)):
            raise ValueError("period_m must be a multiple of tile_m and of 2 * dash_m")
        if not _on_grid(self.period_m, 64 * self.texel_m):
            raise ValueError("period_m must span a multiple of 64 texels (periodic noise and mip levels)")
        if len(self.material_bgr) != len(Material):
            raise ValueError(f"material_bgr needs {len(Material)} colours")

    @property
    def texture_size(self) -> int:
        """Texels per period along each axis."""
        return round(self.period_m / self.texel_m)

    def ground_material(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Material id (int8, see Material) at world ground points (x_m, y_m broadcast together).

        Terms depending on x alone or y alone are computed before broadcasting, so a grid given as a
        row of x and a column of y costs O(n) per term.
        """
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        p, w, curb_w = self.period_m, self.road_width_m, self.curb_width_m
        u = np.mod(x - self.road_offset_xy_m[0], p)
        v = np.mod(y - self.road_offset_xy_m[1], p)
        road_u, road_v = u < w, v < w
        curb = (u < w + curb_w) | (u >= p - curb_w) | (v < w + curb_w) | (v >= p - curb_w)
        half_mark = self.marking_width_m / 2
        mark_u = (np.abs(u - w / 2) < half_mark) & (np.mod(v, 2 * self.dash_m) < self.dash_m)
        mark_v = (np.abs(v - w / 2) < half_mark) & (np.mod(u, 2 * self.dash_m) < self.dash_m)
        marking = (road_v & ~road_u & mark_v) | (road_u & ~road_v & mark_u)
        grass = np.zeros(np.broadcast_shapes(x.shape, y.shape), dtype=bool)
        for x0, y0, sx, sy in self.grass_patches:
            grass |= (np.mod(x - x0, p) < sx) & (np.mod(y - y0, p) < sy)
        half_joint = self.joint_width_m / 2
        joint_x = np.mod(x - self.tile_offset_xy_m[0] + half_joint, self.tile_m) < self.joint_width_m
        joint_y = np.mod(y - self.tile_offset_xy_m[1] + half_joint, self.tile_m) < self.joint_width_m
        mat = np.where(joint_x | joint_y, np.int8(Material.JOINT), np.int8(Material.SIDEWALK))
        mat = np.where(grass, np.int8(Material.GRASS), mat)
        mat = np.where(curb, np.int8(Material.CURB), mat)
        mat = np.where(road_u | road_v, np.int8(Material.ROAD), mat)
        return np.where(marking, np.int8(Material.MARKING), mat)

    def ground_texture(self) -> np.ndarray:
        """One period of the ground colour, (n, n, 3) uint8 BGR with n = texture_size.

        Texel [j, i] (row j = y, column i = x) is the colour of the world square
        [i * texel_m, (i + 1) * texel_m) x [j * texel_m, (j + 1) * texel_m), repeated every period_m.
        Deterministic from texture_seed.
        """
        n = self.texture_size
        centres = (np.arange(n) + 0.5) * self.texel_m
        mat = self.ground_material(centres[None, :], centres[:, None])
        rng = np.random.default_rng(self.texture_seed)
        tiles_per_period = round(self.period_m / self.tile_m)
        tile_shade = rng.standard_normal((tiles_per_period, tiles_per_period)).astype(np.float32)
        tile_x = (np.mod(centres - self.tile_offset_xy_m[0], self.period_m) // self.tile_m).astype(int)
        tile_y = (np.mod(centres - self.tile_offset_xy_m[1], self.period_m) // self.tile_m).astype(int)
        layers = (
            tile_shade[tile_y[:, None], tile_x[None, :]],
            rng.standard_normal((n, n), dtype=np.float32),
            _periodic_noise(rng, n, 8),
            _periodic_noise(rng, n, 64),
        )
        amplitudes = np.array([style[0] for style in _STYLE], dtype=np.float32)
        clip = np.array([style[1] for style in _STYLE], dtype=np.float32)
        modulation = np.ones((n, n), dtype=np.float32)
        for k, layer in enumerate(layers):
            modulation += amplitudes[:, k][mat] * layer
        np.maximum(modulation, clip[:, 0][mat], out=modulation)
        np.minimum(modulation, clip[:, 1][mat], out=modulation)
        palette = np.zeros((256, 1, 3), dtype=np.uint8)
        palette[: len(Material), 0] = self.material_bgr
        base = cv2.LUT(cv2.merge([mat.view(np.uint8)] * 3), palette)
        return cv2.multiply(base, cv2.merge([modulation] * 3), dtype=cv2.CV_8U)

    def lighting_gain_bgr(self, t_s: float) -> np.ndarray:
        """Global per-channel light gain (3,) at time t_s: passing clouds dim and cool the light."""
        phases = np.asarray(self.cloud_phases_rad)
        waves = np.sin(2 * np.pi * t_s / np.asarray(self.cloud_periods_s) + phases)
        cloud = 0.5 + 0.5 * float(np.mean(waves))  # in [0, 1], smooth and slow
        gain = 1.0 - self.cloud_depth * cloud
        tint = np.array([1.0 + 0.06 * cloud, 1.0, 1.0 - 0.06 * cloud])  # bluer under cloud
        return gain * tint

    def pedestrian_xy(self, t_s: float) -> np.ndarray:
        """Centres (n, 2) of the pedestrian boxes at time t_s, in world metres."""
        if not self.pedestrians:
            return np.zeros((0, 2))
        ped = self.pedestrians
        start = np.array([(q.start_x_m, q.start_y_m) for q in ped])
        velocity = np.array([(q.vx_mps, q.vy_mps) for q in ped])
        half = np.array([(q.length_m / 2, q.width_m / 2) for q in ped])
        xmin, ymin, xmax, ymax = self.bounds_xy
        return _bounce(start, velocity, np.array([xmin, ymin]) + half, np.array([xmax, ymax]) - half, t_s)


def _periodic_noise(rng: np.random.Generator, n: int, cell: int) -> np.ndarray:
    """(n, n) float32 smooth noise with features ~cell texels, unit std, periodic with period n."""
    m = n // cell
    coarse = rng.standard_normal((m, m)).astype(np.float32)
    pad = 2  # bicubic support, so the wrap padding makes the result exactly periodic
    up = cv2.resize(np.pad(coarse, pad, mode="wrap"), ((m + 2 * pad) * cell,) * 2, interpolation=cv2.INTER_CUBIC)
    out = up[pad * cell : pad * cell + n, pad * cell : pad * cell + n]
    return (out / out.std()).astype(np.float32)


def _snap(value_m: float, step_m: float) -> float:
    return round(value_m / step_m) * step_m


def make_scene(
    rng: np.random.Generator, bounds_xy: tuple[float, float, float, float] = (-40.0, -40.0, 40.0, 40.0)
) -> Scene:
    """A random sidewalk world, fully determined by rng's state. The ground is infinite; posts and
    pedestrians are placed inside bounds_xy = (xmin, ymin, xmax, ymax) in metres (their number grows
    with its area)."""
    period, texel, tile = 25.6, 0.01, 1.6
    road_w, curb_w = 6.0, 0.2
    ox = _snap(rng.uniform(0, period), texel)
    oy = _snap(rng.uniform(0, period), texel)
    walk0 = road_w + curb_w  # sidewalk starts after road and curb, in cell coordinates

    patches: list[tuple[float, float, float, float]] = []
    for along_x in (True, False):  # planting strips next to the curbs
        for _ in range(int(rng.integers(1, 4))):
            start = _snap(rng.uniform(0, period), tile)
            length = tile * int(rng.integers(2, 6))
            depth = _snap(tile * 0.75, texel)
            x0, y0 = (ox + start, oy + walk0) if along_x else (ox + walk0, oy + start)
            size = (length, depth) if along_x else (depth, length)
            patches.append((_snap(x0 % period, texel), _snap(y0 % period, texel), *size))

    def jitter(bgr: BGR, amount: int) -> BGR:
        """Shift the brightness by up to amount, tint each channel by up to 2 (keeps the hue)."""
        shift = rng.integers(-amount, amount + 1) + rng.integers(-2, 3, size=3)
        return tuple(int(v) for v in np.clip(np.asarray(bgr) + shift, 0, 255))  # type: ignore[return-value]

    bare = Scene(
        bounds_xy=bounds_xy,
        period_m=period,
        texel_m=texel,
        road_offset_xy_m=(ox, oy),
        road_width_m=road_w,
        curb_width_m=curb_w,
        marking_width_m=0.12,
        dash_m=1.6,
        tile_m=tile,
        tile_offset_xy_m=(_snap((ox + walk0) % period, texel), _snap((oy + walk0) % period, texel)),
        joint_width_m=0.02,
        grass_patches=tuple(patches),
        material_bgr=(
            jitter((168, 172, 174), 8),
            (70, 74, 78),
            jitter((196, 198, 200), 6),
            jitter((72, 74, 76), 6),
            (225, 240, 245),
            jitter((62, 138, 84), 10),
        ),
        texture_seed=int(rng.integers(2**62)),
        posts=(),
        pedestrians=(),
        sky_zenith_bgr=jitter((205, 150, 95), 10),
        sky_horizon_bgr=jitter((235, 222, 208), 6),
        sun_azimuth_rad=float(rng.uniform(-math.pi, math.pi)),
        sun_elevation_rad=float(rng.uniform(math.radians(30), math.radians(60))),
        cloud_periods_s=tuple(float(v) for v in rng.uniform(20.0, 90.0, 3)),
        cloud_phases_rad=tuple(float(v) for v in rng.uniform(0, 2 * math.pi, 3)),
        cloud_depth=float(rng.uniform(0.15, 0.3)),
    )
    posts = _make_posts(rng, bare)
    return replace(bare, posts=posts, pedestrians=_make_pedestrians(rng, bare))


def _sidewalk_points(rng: np.random.Generator, scene: Scene, n: int) -> np.ndarray:
    """Up to n random points inside the bounds that lie on plain sidewalk or joints."""
    xmin, ymin, xmax, ymax = scene.bounds_xy
    xy = rng.uniform((xmin, ymin), (xmax, ymax), size=(4 * n, 2))
    mat = scene.ground_material(xy[:, 0], xy[:, 1])
    return xy[(mat == Material.SIDEWALK) | (mat == Material.JOINT)][:n]


def _make_posts(rng: np.random.Generator, scene: Scene) -> tuple[Post, ...]:
    """Lamp posts in a row just behind each curb, plus random bollards, signs and trunks on sidewalks."""
    xmin, ymin, xmax, ymax = scene.bounds_xy
    p, (ox, oy) = scene.period_m, scene.road_offset_xy_m
    walk0 = scene.road_width_m + scene.curb_width_m
    inset = walk0 + 0.45
    along = walk0 + 3.2 + p / 4 * np.arange(3)  # positions along a sidewalk within one cell
    posts: list[Post] = []
    for i in range(math.floor((xmin - ox) / p), math.ceil((xmax - ox) / p) + 1):
        for j in range(math.floor((ymin - oy) / p), math.ceil((ymax - oy) / p) + 1):
            x0, y0 = ox + i * p, oy + j * p
            sites = [(x0 + a, y0 + inset) for a in along] + [(x0 + inset, y0 + a) for a in along]
            for x, y in sites:
                if xmin <= x <= xmax and ymin <= y <= ymax and rng.random() < 0.8:
                    posts.append(Post(float(x), float(y), 0.08, 4.5, (60, 66, 58)))
    area = (xmax - xmin) * (ymax - ymin)
    palette = ((40, 40, 200), (30, 190, 230), (150, 150, 150), (160, 90, 30), (40, 70, 110))
    for x, y in _sidewalk_points(rng, scene, int(area / 120)):
        colour = palette[int(rng.integers(len(palette)))]
        posts.append(Post(float(x), float(y), float(rng.uniform(0.05, 0.2)), float(rng.uniform(0.8, 2.8)), colour))
    return tuple(posts)


def _make_pedestrians(rng: np.random.Generator, scene: Scene) -> tuple[Pedestrian, ...]:
    xmin, ymin, xmax, ymax = scene.bounds_xy
    n = max(1, int((xmax - xmin) * (ymax - ymin) / 400))
    peds = []
    for x, y in _sidewalk_points(rng, scene, n):
        speed = rng.uniform(0.8, 1.6)
        heading = rng.integers(4) * math.pi / 2  # people walk along the sidewalks
        b, g, r = (int(c) for c in rng.integers(30, 230, 3))
        peds.append(
            Pedestrian(
                float(x),
                float(y),
                float(speed * math.cos(heading)),
                float(speed * math.sin(heading)),
                0.45,
                0.4,
                float(rng.uniform(1.5, 1.9)),
                (b, g, r),
            )
        )
    return tuple(peds)
