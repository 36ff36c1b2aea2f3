"""Seeing the samples: frames with their future trajectories drawn on them, the anchors, and
intervention pairs.

Inputs (build layout, :mod:`fleetdata.schemas.layout`): ``samples/`` (``traj_m``: 20 future
waypoints (dx, dy, dθ) in the robot base frame at the target tick, REP-103, metres and radians),
``frames/`` (the 352x128 view of each tick), ``video/<source>/views.json`` (each episode's
:class:`fleetdata.schemas.view.ViewGeometry`: the view's pinhole camera at the lens centre, base
frame), ``preferences/`` pairs (``x_minus_m``: the policy's plan, ``x_plus_m`` with
``x_plus_valid``: what the human drove, both in the robot frame at the pair's tick),
``anchors/anchors.npy`` and ``stats/normalization.json`` (the anchors in metres per dataset).

A trajectory is drawn where its waypoints touch the ground: the points (dx, dy, 0) of the base
frame (z = 0 is the ground under the robot), from the robot's own position (0, 0, 0), projected
into the frame through the view geometry; segments are cut where they pass behind the lens
(:data:`NEAR_M` in front of it) and the image edges clip the rest. Frames are drawn at
:data:`SCALE` times their size. Colours: the ground truth ``traj_m`` :data:`TRUTH_RGB`, the
policy's plan x- :data:`PLAN_RGB`, the human's correction x+ :data:`HUMAN_RGB` (its valid
waypoints only).

Choice: per dataset, the :data:`SAMPLES_PER_DATASET` samples with a frame of smallest hash of
(episode_id, tick) seeded by :data:`GALLERY_SEED` (:mod:`fleetdata.pipeline.report.partials`: the
first of the contact sheet's candidates), so a dataset's picks do not move when another dataset
changes and do not depend on how the build's sources are grouped; their frames, trajectories and
views come from the per-source partials; pairs: up to :data:`PAIRS_SHOWN` of all pairs sorted by
pair id, seeded by :data:`GALLERY_SEED`, drawn on their newest context frame (the pairs table's).

:func:`gallery_section` is the report's section; :func:`draw_sample` draws one sample to a PNG.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import polars as pl

from fleetdata.pipeline.labels.stage import LabelConfig
from fleetdata.pipeline.report import data as rd
from fleetdata.pipeline.report import partials as rpt
from fleetdata.pipeline.report import plots as rp
from fleetdata.pipeline.report.page import Data, Plot, Section, absent
from fleetdata.schemas import layout
from fleetdata.schemas.shard_format import SAMPLE_KEY_FORMAT, parse_sample_key, sample_key
from fleetdata.schemas.tables import CONTEXT_TICKS, HORIZON_WAYPOINTS, IMAGE_HEIGHT, IMAGE_WIDTH, TICK_HZ
from fleetdata.schemas.trajectory import nearest_anchor, traj_in_metres
from fleetdata.schemas.view import ViewGeometry, views_from_document
from fleetdata.storage.atomic import write_bytes_atomic

GALLERY_SEED = 19
SAMPLES_PER_DATASET = 4
PAIRS_SHOWN = 4
SCALE = 2  # drawn frames are this many times the frame size: lines and dots stay legible
NEAR_M = 0.05  # segments are cut this far in front of the lens (the pinhole divides by depth)
TRUTH_RGB = (255, 200, 0)
PLAN_RGB = (235, 45, 45)
HUMAN_RGB = (30, 215, 90)
GOAL_RGB = (230, 60, 230)
BOUNDARY_RGB = (0, 230, 255)  # the edge of the view's valid pixels (ViewGeometry.valid_boundary)
TOP_VIEW_PX = 150  # the top-view inset drawn where no waypoint of the truth is in view
TOP_VIEW_M = 5.0  # its half-width in metres (the trajectory and goal clamped to its edge)
VIEWS = layout.pattern(layout.VIDEO_VIEWS)


class UnknownSample(ValueError):
    """A sample key that is malformed or names no sample of the build; the message says how to find keys."""


@dataclass(frozen=True)
class Overlay:
    """One trajectory to draw: (20, 3) (dx, dy, dθ) in the robot frame at the frame's tick, metres
    and radians; ``valid`` (20,) the waypoints to draw (a leading run for a masked x+)."""

    label: str
    rgb: tuple[int, int, int]
    traj_m: np.ndarray
    valid: np.ndarray


# --- drawing ------------------------------------------------------------------------------------


def ground_segments(geometry: ViewGeometry, overlay: Overlay) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The overlay's ground path from the robot (0, 0, 0) through its valid waypoints (dx, dy, 0),
    in view pixels: segments (S, 2, 2) (each cut at :data:`NEAR_M` in front of the lens; those
    wholly behind it dropped), waypoint pixels (N, 2) and whether each is in the image (N,)."""
    xy = np.asarray(overlay.traj_m, np.float64).reshape(HORIZON_WAYPOINTS, 3)[np.asarray(overlay.valid, bool), :2]
    points = np.concatenate([np.zeros((1, 3)), np.column_stack([xy, np.zeros(len(xy))])])
    depth = geometry.to_optical(points)[:, 2]
    segments = []
    for a, b, za, zb in zip(points[:-1], points[1:], depth[:-1], depth[1:]):
        if za < NEAR_M and zb < NEAR_M:
            continue
        # depth is affine in the base frame, so cutting there is cutting in the optical frame
        if za < NEAR_M:
            a = a + (b - a) * (NEAR_M - za) / (zb - za)
        elif zb < NEAR_M:
            b = a + (b - a) * (NEAR_M - za) / (zb - za)
        segments.append(geometry.project_base_points(np.stack([a, b]))[0])
    uv, inside = geometry.project_base_points(points[1:])
    return np.array(segments).reshape(-1, 2, 2), uv, inside


def _fixed(uv: np.ndarray) -> np.ndarray:
    """View pixels -> pixels of the SCALE-times image in cv2's 4-bit fixed point (far points clamped)."""
    scaled = (np.clip(uv, -1e4, 1e4) + 0.5) * SCALE - 0.5
    return np.round(scaled * 16).astype(np.int32)


def draw_overlays(
    rgb: np.ndarray, geometry: ViewGeometry | None, overlays: Sequence[Overlay]
) -> tuple[np.ndarray, list]:
    """The frame (H, W, 3) RGB uint8, SCALE times larger, with each overlay's ground path and
    waypoint dots drawn, and the edge of the view's valid pixels (:data:`BOUNDARY_RGB`) where its
    coverage is below 1; and per overlay the number of its waypoints inside the image (None when
    ``geometry`` is None or its lens position is unknown: nothing can be placed)."""
    image = cv2.resize(rgb, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_LINEAR)
    if geometry is not None and geometry.valid_boundary:  # coverage < 1: where the source image ends
        edges = [_fixed(np.asarray(line)) for line in geometry.valid_boundary]
        cv2.polylines(image, edges, False, BOUNDARY_RGB, 2, cv2.LINE_AA, shift=4)
    if geometry is None or geometry.lens_base_m is None:
        return image, [None] * len(overlays)
    visible = []
    for overlay in overlays:
        segments, uv, inside = ground_segments(geometry, overlay)
        colour = tuple(int(c) for c in overlay.rgb)
        for a, b in _fixed(segments.reshape(-1, 2)).reshape(-1, 2, 2):
            cv2.line(image, tuple(a), tuple(b), colour, 2, cv2.LINE_AA, shift=4)
        for i, p in zip(np.flatnonzero(inside), _fixed(uv[inside])):
            last = i == len(uv) - 1
            cv2.circle(image, tuple(p), (5 if last else 3) * 16, colour, -1, cv2.LINE_AA, shift=4)
            cv2.circle(image, tuple(p), (5 if last else 3) * 16, (0, 0, 0), 1, cv2.LINE_AA, shift=4)
        visible.append(int(inside.sum()))
    return image, visible


def _goal(pick: dict) -> tuple[float, float] | tuple[None, None]:
    goal = pick.get("goal_xy_m")
    return (None, None) if goal is None else (float(goal[0]), float(goal[1]))


def _nearest(anchors: np.ndarray | None, traj_norm) -> int | None:
    """The nearest anchor's id, as the shards assign it; None without anchors or traj_norm."""
    if anchors is None or traj_norm is None:
        return None
    return int(nearest_anchor(_traj(traj_norm)[None], anchors)[0])


def draw_goal(image: np.ndarray, geometry: ViewGeometry | None, goal_xy: tuple) -> str:
    """The goal's ground point (gx, gy, 0) on the SCALE-times ``image`` (in place): a ring where it
    is in view, a wedge at the image edge pointing to it where it lies in front but outside;
    returns where it is: "in view", "off view" or "behind" ("" when unknown)."""
    if geometry is None or geometry.lens_base_m is None or goal_xy[0] is None:
        return ""
    point = np.array([[goal_xy[0], goal_xy[1], 0.0]])
    if geometry.to_optical(point)[0, 2] < NEAR_M:
        return "behind"
    uv, inside = geometry.project_base_points(point)
    if inside[0]:
        centre = tuple(_fixed(uv)[0])
        cv2.circle(image, centre, 9 * 16, GOAL_RGB, 3, cv2.LINE_AA, shift=4)
        cv2.circle(image, centre, 9 * 16, (0, 0, 0), 1, cv2.LINE_AA, shift=4)
        return "in view"
    h, w = image.shape[0] / SCALE, image.shape[1] / SCALE
    edge = np.clip(uv[0], [0.0, 0.0], [w - 1.0, h - 1.0])
    out = (uv[0] - edge) / max(float(np.linalg.norm(uv[0] - edge)), 1e-9)  # unit vector towards the goal
    tip = (edge + 0.5) * SCALE - 0.5
    base, side = tip - out * 16, np.array([-out[1], out[0]]) * 8
    wedge = np.round(np.stack([tip, base + side, base - side]) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(image, [wedge], GOAL_RGB, cv2.LINE_AA, 4)
    cv2.polylines(image, [wedge], True, (0, 0, 0), 1, cv2.LINE_AA, 4)
    return "off view"


def top_view(traj_m, goal_xy: tuple) -> np.ndarray:
    """A TOP_VIEW_PX square top view (forward up, left left, +-TOP_VIEW_M) of the trajectory from
    the robot (triangle) and the goal (ring), RGB uint8: the fallback where the frame shows none."""
    px = TOP_VIEW_PX
    panel = np.full((px, px, 3), 255, np.uint8)
    cv2.rectangle(panel, (0, 0), (px - 1, px - 1), (120, 120, 120), 1)
    scale = (px / 2 - 8) / TOP_VIEW_M
    origin = np.array([px / 2, px - 10.0])

    def at(xy: np.ndarray) -> np.ndarray:  # (x forward, y left) metres -> pixels, clamped to the panel
        uv = origin + np.stack([-xy[..., 1], -xy[..., 0]], axis=-1) * scale
        return np.round(np.clip(uv, 2, px - 3) * 16).astype(np.int32)

    path = at(np.concatenate([np.zeros((1, 2)), _traj(traj_m)[:, :2]]))
    cv2.polylines(panel, [path.reshape(-1, 1, 2)], False, tuple(int(c * 0.8) for c in TRUTH_RGB), 2, cv2.LINE_AA, 4)
    if goal_xy[0] is not None:
        cv2.circle(panel, tuple(at(np.array(goal_xy))), 6 * 16, GOAL_RGB, 2, cv2.LINE_AA, shift=4)
    tip = origin + np.array([[0, -7], [-5, 4], [5, 4]])
    cv2.fillPoly(panel, [np.round(tip * 16).astype(np.int32).reshape(-1, 1, 2)], (0, 0, 0), cv2.LINE_AA, 4)
    cv2.putText(
        panel, f"top view, +-{TOP_VIEW_M:g} m", (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA
    )
    return panel


def context_strip(thumbs: Sequence[bytes | None] | None, stride: int | None, width: int) -> np.ndarray:
    """The context frames' thumbnails (oldest first) in two rows as wide as ``width``, each over
    a label with its time before t; a grey cell where a frame is missing. RGB uint8."""
    n, per_row, gap, label_px = CONTEXT_TICKS + 1, (CONTEXT_TICKS + 2) // 2, 2, 13
    cw = (width - (per_row - 1) * gap) // per_row
    cells = [None if t is None else cv2.imdecode(np.frombuffer(t, np.uint8), cv2.IMREAD_COLOR) for t in thumbs or []]
    shape = next((c.shape for c in cells if c is not None), (IMAGE_HEIGHT, IMAGE_WIDTH))  # none: the contract's
    ch = round(shape[0] * cw / shape[1])
    strip = np.full((2 * (ch + label_px + gap), width, 3), 255, np.uint8)
    for i in range(n):
        top, left = (i // per_row) * (ch + label_px + gap), (i % per_row) * (cw + gap)
        cell = cells[i] if i < len(cells) else None
        if cell is None:
            strip[top : top + ch, left : left + cw] = 200
        else:
            strip[top : top + ch, left : left + cw] = cv2.cvtColor(
                cv2.resize(cell, (cw, ch), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB
            )
        label = "t" if i == n - 1 else (f"t - {(n - 1 - i) * stride / TICK_HZ:.2f} s" if stride else "")
        cv2.putText(strip, label, (left + 2, top + ch + label_px - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1,
                    cv2.LINE_AA)  # fmt: skip
    return strip


def sample_tile(rgb: np.ndarray, view: ViewGeometry | None, pick: dict, anchor: int | None) -> tuple[np.ndarray, list]:
    """One gallery sample, RGB uint8: the frame at SCALE with the truth and the goal drawn (and,
    when no truth waypoint is in view, the top-view inset), a line naming goal, nearest anchor and
    speed, and the context strip; and the truth's waypoints in view (as :func:`draw_overlays`)."""
    image, visible = draw_overlays(rgb, view, [truth_overlay(pick["traj_m"])])
    goal = _goal(pick)
    where = draw_goal(image, view, goal)
    if visible[0] in (0, None):
        image[4 : 4 + TOP_VIEW_PX, 4 : 4 + TOP_VIEW_PX] = top_view(pick["traj_m"], goal)
    if goal[0] is None:
        goal_text = "goal: none"
    else:
        side = "left" if goal[1] >= 0 else "right"
        goal_text = f"goal ({pick['goal_source']}): {goal[0]:.1f} m ahead, {abs(goal[1]):.1f} m {side}"
        goal_text += f", {where}" if where else ""
    speed = pick.get("speed_mps")
    parts = [
        goal_text,
        f"nearest anchor #{anchor}" if anchor is not None else "nearest anchor: no anchors",
        f"{speed:.2f} m/s" if speed is not None else "speed: no timeline",
    ]
    legend = _legend(image.shape[1], [("  |  ".join(parts), (0, 0, 0))])
    strip = context_strip(pick.get("context"), pick.get("context_stride"), image.shape[1])
    return np.concatenate([image, legend, strip]), visible


# --- reading ------------------------------------------------------------------------------------


def load_views(root: Path) -> dict[str, ViewGeometry]:
    """Episode id -> view geometry, from every ``video/<source>/views.json`` of the build."""
    views: dict[str, ViewGeometry] = {}
    for path in rd.input_files(root, VIEWS):
        views.update(views_from_document(json.loads(path.read_text()), path.relative_to(root).as_posix()))
    return views


def _at_tick(path: Path, tick: int, column: str):
    """``column`` of the row of ``tick`` in the per-episode table ``path``; None when the file or the row is absent."""
    if not path.is_file():
        return None
    rows = rd.collect(pl.scan_parquet(path).filter(pl.col("tick") == tick).select(column))
    return rows[column][0] if rows.height else None


def frame_rgb(root: Path, episode_id: str, tick: int) -> np.ndarray | None:
    """The frame of ``tick`` as (H, W, 3) RGB uint8; None when frames/ has no row for it."""
    path = root / layout.FRAMES.format(episode_id=episode_id)
    jpeg = _at_tick(path, tick, "jpeg")
    if jpeg is None:
        return None
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path.relative_to(root).as_posix()} tick {tick}: frame JPEG does not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _traj(values) -> np.ndarray:
    return np.asarray(values, np.float64).reshape(HORIZON_WAYPOINTS, 3)


def pair_overlays(pair: dict) -> list[Overlay]:
    """A preference pair's plan x- and the human's valid x+ waypoints."""
    return [
        Overlay("policy plan x-", PLAN_RGB, _traj(pair["x_minus_m"]), np.ones(HORIZON_WAYPOINTS, bool)),
        Overlay("human x+", HUMAN_RGB, _traj(pair["x_plus_m"]), np.asarray(pair["x_plus_valid"], bool)),
    ]


def truth_overlay(traj_m) -> Overlay:
    return Overlay("ground truth traj_m", TRUTH_RGB, _traj(traj_m), np.ones(HORIZON_WAYPOINTS, bool))


PAIR_COLUMNS = (
    "pair_id",
    "episode_id",
    "tick",
    "dataset_id",
    "robot_instance",
    "x_plus_m",
    "x_plus_valid",
    "x_minus_m",
)


def _pairs(root: Path, query) -> pl.DataFrame | None:
    files = rd.preference_files(root, "preference_pairs")
    return None if not files else rd.collect(query(pl.scan_parquet(files).select(*PAIR_COLUMNS)))


# --- the choice ---------------------------------------------------------------------------------


def _sample_traj(root: Path, episode_id: str, tick: int) -> np.ndarray | None:
    traj = _at_tick(root / layout.SAMPLES.format(episode_id=episode_id), tick, "traj_m")
    return None if traj is None else _traj(traj.to_numpy())


def _decoded(jpeg: bytes, where: str) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{where}: frame JPEG does not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _pair_frame(root: Path, pair_id: str) -> np.ndarray | None:
    """The newest context frame (the pair's tick t) of pair ``pair_id``, from its preferences
    table (so no frame file is read); None when it has none."""
    files = rd.preference_files(root, "preference_pairs")
    rows = rd.collect(
        pl.scan_parquet(files).filter(pl.col("pair_id") == pair_id).select(pl.col("context_frames").list.last())
    )
    jpeg = rows["context_frames"][0] if rows.height else None
    return None if jpeg is None else _decoded(jpeg, f"preferences pair {pair_id} context frame t")


# --- the report section -------------------------------------------------------------------------


def _title(robot: str, key: str, visible: list) -> str:
    shown = "lens unknown: not drawn" if visible[0] is None else "/".join(str(v) for v in visible) + " in view"
    return f"{robot} · {key} · {shown}"


def gallery_section(
    root: Path, names: rd.Names, colours: dict, episodes: pl.DataFrame | None, parts: rpt.Partial | None = None
) -> Section:
    """The gallery: per dataset a sheet of seeded samples with their ground-truth trajectory drawn,
    a panel of the anchors in metres per dataset, and intervention pairs with x- and x+. The
    samples, their frames and views come from the merged partial ``parts`` (default: the build's,
    :func:`fleetdata.pipeline.report.partials.build_partials`)."""
    title = "Gallery: samples with their future drawn"
    intro = (
        f"Per dataset, the {SAMPLES_PER_DATASET} samples with a frame of smallest hash of (episode, tick) seeded "
        f"with {GALLERY_SEED}: the newest context frame "
        f"(the target tick t) with the ground-truth 4 s trajectory traj_m drawn where its waypoints touch the "
        f"ground (z = 0 in the robot frame at t), projected through the frame's view geometry "
        f"(video/<source>/views.json: the level pinhole view at the lens centre), drawn at {SCALE}x. Titles: "
        f"robot, sample key ({SAMPLE_KEY_FORMAT}: `fleetdata show BUILD KEY` draws it) and the waypoints inside the "
        f"image (of 20). Yellow: traj_m; red: the policy's logged plan x-; green: the human's executed x+ "
        f"(valid waypoints, up to the hand-back). Dots are waypoints, the big dot the last (t + 4 s). Magenta: "
        f"the sample's goal (a ring; a wedge at the edge points to a goal outside the view). Below each "
        f"sample: goal, nearest anchor id (of traj_norm, as the shards assign it), speed at t, and its 11 "
        f"context frames; a sample with no waypoint in view gets a top view of its trajectory, inset."
    )
    if parts is None and episodes is not None:
        parts = rpt.build_partials(root, LabelConfig().min_intervention_s)
    inputs = parts.stats["inputs"] if parts is not None else {}
    if episodes is None or not inputs.get("frames") or not inputs.get("samples"):
        return absent("gallery", title, intro, [rd.FRAMES, rd.SAMPLES])
    assert parts is not None  # the inputs checked above are its
    robots = dict(episodes.select("episode_id", "robot_instance").iter_rows())
    plots, listing = [], []
    summary: dict = {"present": True, "seed": GALLERY_SEED, "samples": {}, "pairs": []}
    anchors = rd.load_anchors(root)
    chosen = rpt.candidates(parts, "frame").group_by("dataset_id", maintain_order=True).head(SAMPLES_PER_DATASET)
    for (dataset_id,), part in chosen.group_by("dataset_id", maintain_order=True):
        dataset = names.dataset(dataset_id)
        images, titles = [], []
        for pick in part.sort("episode_id", "tick").iter_rows(named=True):
            episode_id, tick = pick["episode_id"], pick["tick"]
            key = sample_key(episode_id, tick)
            view = ViewGeometry.from_dict(json.loads(pick["view"])) if pick["view"] else None
            rgb = _decoded(pick["jpeg"], f"{layout.FRAMES.format(episode_id=episode_id)} tick {tick}")
            anchor = _nearest(anchors, pick["traj_norm"])
            image, visible = sample_tile(rgb, view, pick, anchor)
            images.append(image)
            titles.append(_title(robots[episode_id], key, visible))
            listing.append(
                _listed("sample", dataset, key, robots[episode_id], view, visible[0], None, None)
                + (pick["goal_source"], *_goal(pick), anchor, pick["speed_mps"], visible[0] in (0, None))
            )
            summary["samples"].setdefault(dataset, []).append(key)
        if images:
            name = re.sub(r"[^A-Za-z0-9_.-]", "_", dataset)
            plots.append(
                Plot(
                    f"samples_{name}",
                    rp.contact_sheet_figure(images, titles, cols=2),
                    f"{dataset}: seeded samples, the ground-truth trajectory (yellow) and the goal (magenta "
                    f"ring) on the frame of tick t; below, goal, nearest anchor and speed, and the 11 context "
                    f"frames, oldest first (seconds before t).",
                    f"{dataset} frames with their future trajectories drawn",
                    ("picks",),
                )
            )
    missing = []
    scales = rd.dataset_scales(root)
    if anchors is not None and scales:
        in_m = {d: traj_in_metres(anchors, s) for d, s in scales.items()}
        caption = "The anchors in metres, one panel per dataset at its scale: " + ", ".join(
            f"{d}: s = {s:.3g} m" for d, s in scales.items()
        )
        plots.append(Plot("anchors", rp.gallery_anchors_figure(in_m, colours), caption, "the anchors in metres"))
    else:
        missing.append(f"{rd.ANCHORS} and {rd.NORMALIZATION}")
    pairs = _pairs(root, lambda lf: lf.sort("pair_id"))
    if pairs is not None and pairs.height:
        picked = np.sort(
            np.random.default_rng(GALLERY_SEED).choice(pairs.height, min(PAIRS_SHOWN, pairs.height), replace=False)
        )
        images, titles = [], []
        pair_views = {e: ViewGeometry.from_dict(json.loads(g)) for e, g in parts.stats["pair_views"]}
        for pair in (pairs.row(int(i), named=True) for i in picked):
            frame = _pair_frame(root, pair["pair_id"])
            if frame is None:
                continue
            view = pair_views.get(pair["episode_id"])
            image, visible = draw_overlays(frame, view, pair_overlays(pair))
            images.append(image)
            titles.append(_title(pair["robot_instance"], pair["pair_id"], visible))
            dataset = names.dataset(pair["dataset_id"])
            listing.append(
                _listed("pair", dataset, pair["pair_id"], pair["robot_instance"], view, None, *visible) + (None,) * 6
            )
            summary["pairs"].append(pair["pair_id"])
        if images:
            plots.append(
                Plot(
                    "pairs",
                    rp.contact_sheet_figure(images, titles, cols=2),
                    "Intervention pairs at their takeover tick: the policy's plan x- (red) and the human's "
                    "executed x+ (green, valid waypoints) on the same frame; titles count x- / x+ waypoints in view.",
                    "intervention pairs: plan and correction drawn on the frame",
                    ("picks",),
                )
            )
    else:
        missing.append("preferences/ pairs")
    data = (Data("picks", pl.DataFrame(listing, schema=PICKS_SCHEMA, orient="row")),)
    return Section("gallery", title, intro, tuple(plots), (), data, summary, tuple(missing))


PICKS_SCHEMA = {
    "kind": pl.String,
    "dataset": pl.String,
    "key": pl.String,
    "robot_instance": pl.String,
    "view_id": pl.String,
    "lens_known": pl.Boolean,
    "truth_in_view": pl.Int64,
    "plan_in_view": pl.Int64,
    "human_in_view": pl.Int64,
    "goal_source": pl.String,
    "goal_x_m": pl.Float64,
    "goal_y_m": pl.Float64,
    "nearest_anchor": pl.Int64,
    "speed_mps": pl.Float64,
    "top_view": pl.Boolean,  # no waypoint of the truth in view: the top-view inset drawn
}


def _listed(kind, dataset, key, robot, view: ViewGeometry | None, truth, plan, human) -> tuple:
    lens = view is not None and view.lens_base_m is not None
    return (kind, dataset, key, robot, view.view_id if view else None, lens, truth, plan, human)


# --- one sample ---------------------------------------------------------------------------------


def _legend(width: int, lines: Sequence[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    """A white strip with one line of text per entry, in its colour (RGB uint8)."""
    line_px = 18
    strip = np.full((line_px * len(lines) + 6, width, 3), 255, np.uint8)
    for i, (text, rgb) in enumerate(lines):
        ink = tuple(int(c * 0.75) for c in rgb)  # darker than the line colours: legible on white
        cv2.putText(strip, text, (6, line_px * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, ink, 1, cv2.LINE_AA)
    return strip


def _unknown(root: Path, key: str, why: str) -> UnknownSample:
    examples = []
    for path in rd.input_files(root, rd.SAMPLES)[:3]:
        tick = rd.collect(pl.scan_parquet(path).select("tick").head(1))["tick"]
        examples += [sample_key(path.stem, int(t)) for t in tick]
    hint = f" (e.g. {', '.join(examples)})" if examples else " (this build has no samples/ yet)"
    return UnknownSample(
        f"{root}: no sample {key!r}: {why}. A sample key is {SAMPLE_KEY_FORMAT}, one per row of "
        f"samples/<episode_id>.parquet: its episode_id and tick{hint}; the report's gallery-picks.csv "
        "lists the gallery's keys"
    )


def draw_sample(build: Path, sample_key: str, out: Path) -> Path:
    """Draw one sample to the PNG ``out`` (written atomically) and return ``out``: its newest context
    frame (tick t) at SCALE times the frame size with the ground-truth trajectory, and where a
    preference pair sits at that tick its plan x- and the human's x+; a legend strip below names the
    key, robot, time and colours. The frame alone, said so, when the lens position is unknown.

    Raises :class:`UnknownSample` for a malformed key or one naming no sample of ``build`` (the
    message says how to find keys), ValueError when the sample's tick has no frame or the build
    records no view geometry for its episode (a build from before views.json: re-run its video stage).
    """
    root = Path(build)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such build directory")
    try:
        episode_id, tick = parse_sample_key(sample_key)
    except ValueError as exc:
        raise UnknownSample(str(exc)) from exc
    traj = _sample_traj(root, episode_id, tick)
    if traj is None:
        raise _unknown(root, sample_key, f"no sample at tick {tick} of episode {episode_id}")
    rgb = frame_rgb(root, episode_id, tick)
    if rgb is None:
        raise ValueError(f"{root}: sample {sample_key} has no frame in {layout.FRAMES.format(episode_id=episode_id)}")
    views = load_views(root)
    if episode_id not in views:
        raise ValueError(
            f"{root}: no view geometry for episode {episode_id} in {VIEWS} (built before the video stage "
            "recorded it: re-run the build)"
        )
    pairs = _pairs(
        root, lambda lf: lf.filter((pl.col("episode_id") == episode_id) & (pl.col("tick") == tick)).sort("pair_id")
    )
    overlays = [truth_overlay(traj)]
    for pair in pairs.iter_rows(named=True) if pairs is not None else ():
        overlays += pair_overlays(pair)
    image, visible = draw_overlays(rgb, views[episode_id], overlays)
    lines = [(f"{sample_key}  t = {tick / TICK_HZ:.2f} s", (0, 0, 0))]  # ASCII: cv2's fonts have no more
    if views[episode_id].valid_boundary:
        lines.append((f"edge of the source image (view coverage {views[episode_id].coverage:.1%})", BOUNDARY_RGB))
    if visible[0] is None:
        lines.append(("lens position unknown (no camera mounting): trajectories not drawn", (0, 0, 0)))
    else:
        lines += [
            (f"{o.label}: {v} of {int(o.valid.sum())} waypoints in view", o.rgb) for o, v in zip(overlays, visible)
        ]
    sheet = np.concatenate([image, _legend(image.shape[1], lines)])
    ok, png = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    write_bytes_atomic(png.tobytes(), Path(out))
    return Path(out)
