"""Seeing the samples: the view geometry the video stage records, checked against the sample
generator's true cameras; trajectories drawn where they touch the ground; ``draw_sample``; the
report's gallery section."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.report import data as rd
from fleetdata.pipeline.report.gallery import (
    GALLERY_SEED,
    HUMAN_RGB,
    PLAN_RGB,
    SCALE,
    TRUTH_RGB,
    Overlay,
    UnknownSample,
    draw_overlays,
    draw_sample,
    gallery_section,
    ground_segments,
    load_views,
)
from fleetdata.pipeline.report.partials import tick_hashes
from fleetdata.pipeline.report.plots import dataset_colours
from fleetdata.pipeline.video.camera import CameraMount, camera_from_dict
from fleetdata.pipeline.video.view import DEFAULT_PITCH_DOWN_DEG, TargetView, default_view
from fleetdata.schemas import layout
from fleetdata.schemas.registry import load_datasets, packaged_registry
from fleetdata.schemas.tables import PREFERENCE_PAIRS
from fleetdata.schemas.view import ViewGeometry, views_document, views_from_document

DATASETS = ("fleet", "scand_jackal")  # a fisheye and a pinhole camera, both mounted off-centre and tilted


@pytest.fixture(scope="module")
def build(tiny_build) -> Path:
    """A real build of the fleet and Jackal logs up to the samples (frames and views.json included)."""
    _, out, report = tiny_build("gallery", only=DATASETS, processes=False, until="samples")
    assert not report.failed
    return out


def _episodes(root: Path) -> list[dict]:
    return pq.read_table(root / layout.EPISODES).to_pylist()


def _truth(sample_dir: Path, source: str) -> dict:
    """The generator's true calibration (camera model and mount) of the log ``source``."""
    manifest = json.loads((sample_dir / "manifest.json").read_text())
    log = next(entry for entry in manifest["logs"] if entry["path"] == source)
    return json.loads((sample_dir / log["truth"]["meta"]).read_text())["calibration"]


def _probe_points() -> np.ndarray:
    """Base-frame points (metres): the ground 1..8 m ahead, 3 m either side, and 1 m above it."""
    x, y, z = np.meshgrid(np.linspace(1.0, 8.0, 8), np.linspace(-3.0, 3.0, 7), [0.0, 1.0])
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


# --- the recorded geometry against the truth ------------------------------------------------------


def test_views_json_holds_each_episodes_true_lens_and_the_stage_view(build: Path, sample_dir: Path):
    views = load_views(build)
    episodes = _episodes(build)
    assert set(views) == {e["episode_id"] for e in episodes}
    registry = load_datasets()
    for e in episodes:
        truth = _truth(sample_dir, e["source"])
        mount = CameraMount.from_dict(truth["mount"])
        pinned = registry[e["dataset"]].camera.view_hfov_deg
        view = default_view(camera_from_dict(truth["camera"]), hfov_deg=pinned)
        got = views[e["episode_id"]]
        assert got.lens_base_m == (mount.x_m, mount.y_m, mount.z_m)
        frames = pq.read_table(build / layout.FRAMES.format(episode_id=e["episode_id"]), columns=["view_id"])
        assert got.view_id == view.view_id and set(frames["view_id"].to_pylist()) == {view.view_id}
        # the video stage's own projection, with the true mount: one implementation, so equal to the bit
        points = _probe_points()
        want_uv, want_ok = view.project_base_points(points, mount)
        uv, ok = got.project_base_points(points)
        assert np.array_equal(ok, want_ok) and ok.sum() > 20
        assert np.abs(uv[ok] - want_uv[ok]).max() < 1e-9


def test_projection_equals_the_true_cameras_rays_through_a_level_pinhole(build: Path, sample_dir: Path):
    """Each point as the real robot sees it: through the true (tilted, rolled, distorted) camera to
    its source pixel, back to the ray of that pixel, turned into the base frame by the true mount,
    then through a level pinhole pitched 15 degrees down written out by hand. The recorded geometry
    must put it on the same view pixel."""
    registry = load_datasets()
    worst = 0.0
    for e in _episodes(build):
        truth = _truth(sample_dir, e["source"])
        camera, mount = camera_from_dict(truth["camera"]), CameraMount.from_dict(truth["mount"])
        T = mount.T_base_optical()
        points = _probe_points()
        source_px, seen = camera.project((points - T[:3, 3]) @ T[:3, :3])
        rays, back = camera.unproject(source_px)
        d = rays @ T[:3, :3].T  # the pixel's ray, base frame
        hfov = registry[e["dataset"]].camera.view_hfov_deg or default_view(camera).hfov_deg
        f = (352 / 2) / math.tan(math.radians(hfov) / 2)
        p = math.radians(DEFAULT_PITCH_DOWN_DEG)
        z_c = d[:, 0] * math.cos(p) - d[:, 2] * math.sin(p)
        x_c = -d[:, 1]
        y_c = -(d[:, 0] * math.sin(p) + d[:, 2] * math.cos(p))
        want = np.stack([175.5 + f * x_c / z_c, 63.5 + f * y_c / z_c], axis=1)
        uv, ok = load_views(build)[e["episode_id"]].project_base_points(points)
        use = ok & seen & back
        assert use.sum() > 20, e["dataset"]
        err = float(np.abs(uv[use] - want[use]).max())
        worst = max(worst, err)
        assert err < 1e-3, (e["dataset"], err)
    print(f"max projection error against the true cameras: {worst:.2e} px")


@pytest.mark.parametrize("dataset", DATASETS)
def test_a_straight_trajectory_lies_on_the_centre_column_below_the_horizon(build: Path, dataset: str):
    episode = next(e for e in _episodes(build) if e["dataset"] == dataset)
    geometry = load_views(build)[episode["episode_id"]]
    if dataset == "fleet":  # its lens sits 3 mm off the centre line: put it on the line
        x, _, z = geometry.lens_base_m
        geometry = replace(geometry, lens_base_m=(x, 0.0, z))
    assert geometry.lens_base_m[1] == 0.0
    ahead = np.zeros((20, 3))
    ahead[:, 0] = 0.25 * np.arange(1, 21)  # 0.25 .. 5 m straight ahead, on the ground
    overlay = Overlay("ahead", TRUTH_RGB, ahead, np.ones(20, bool))
    segments, uv, inside = ground_segments(geometry, overlay)
    K = np.asarray(geometry.K)
    horizon_v = K[1, 2] - K[1, 1] * math.tan(math.radians(DEFAULT_PITCH_DOWN_DEG))
    assert inside.sum() >= 15 and not inside[0]  # the nearest waypoints are below the image
    assert np.abs(uv[:, 0] - (352 - 1) / 2).max() < 1e-9
    assert np.abs(segments[:, :, 0] - (352 - 1) / 2).max() < 1e-9
    assert (uv[:, 1] > horizon_v).all() and (np.diff(uv[:, 1]) < 0).all()  # farther: higher, never above it
    # the drawn image shows the path's colour at every visible waypoint (SCALE times larger)
    frame = np.zeros((128, 352, 3), np.uint8)
    image, visible = draw_overlays(frame, geometry, [overlay])
    assert image.shape == (128 * SCALE, 352 * SCALE, 3) and visible == [int(inside.sum())]
    drawn = (uv[inside] + 0.5) * SCALE - 0.5
    for i, (u, v) in enumerate(np.round(drawn).astype(int)):
        if (np.hypot(*(drawn[i + 1 :] - drawn[i]).T) > 5).all():  # no later dot's outline covers it
            assert tuple(image[v, u]) == TRUTH_RGB
    assert not image[: max(0, int(drawn[:, 1].min()) - 6)].any()  # nothing above the farthest dot
    assert not image[:, : int(drawn[:, 0].min()) - 8].any() and not image[:, int(drawn[:, 0].max()) + 9 :].any()


def test_a_trajectory_behind_the_lens_is_not_drawn():
    view = TargetView(hfov_deg=90.0)
    geometry = view.geometry(CameraMount(0.3, 0.0, 0.5))
    back = np.zeros((20, 3))
    back[:, 0] = -0.1 * np.arange(1, 21)
    segments, _, inside = ground_segments(geometry, Overlay("back", TRUTH_RGB, back, np.ones(20, bool)))
    assert len(segments) == 0 and not inside.any()
    image, visible = draw_overlays(
        np.zeros((128, 352, 3), np.uint8), geometry, [Overlay("b", TRUTH_RGB, back, np.ones(20, bool))]
    )
    assert visible == [0] and not image.any()
    # no mounting in the calibration (an assumed pinhole): nothing is placed, the frame is only enlarged
    frame = np.full((128, 352, 3), 7, np.uint8)
    image, visible = draw_overlays(frame, view.geometry(None), [Overlay("b", TRUTH_RGB, -back, np.ones(20, bool))])
    assert visible == [None] and image.shape == (256, 704, 3) and (image == 7).all()


def test_view_geometry_json_round_trip_and_unknown_lens():
    view = TargetView(hfov_deg=100.0, pitch_down_deg=12.0)
    g = view.geometry(CameraMount(0.31, -0.02, 0.62, roll_rad=0.1, pitch_rad=0.3))
    doc = json.loads(json.dumps(views_document({"ep1": g, "ep0": replace(g, lens_base_m=None)})))
    back = views_from_document(doc, "views.json")
    assert back == {"ep1": g, "ep0": replace(g, lens_base_m=None)} and list(doc["episodes"]) == ["ep0", "ep1"]
    assert g.view_id == view.view_id and np.allclose(np.asarray(g.K), view.K)
    with pytest.raises(ValueError, match="lens position is unknown"):
        back["ep0"].project_base_points(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="views.json: view geometry lacks 'K'"):
        views_from_document(
            {"version": 1, "episodes": {"e": {k: v for k, v in g.to_dict().items() if k != "K"}}}, "views.json"
        )
    with pytest.raises(ValueError, match="3x3"):
        ViewGeometry("v", 352, 128, [[1, 0], [0, 1]], np.eye(3), None)


# --- draw_sample and the section --------------------------------------------------------------


def _a_moving_sample_key(root: Path) -> str:
    """The first sample of the first episode that ends at least 1.5 m ahead."""
    path = sorted((root / "samples").glob("*.parquet"))[0]
    rows = pq.read_table(path, columns=["tick", "traj_m"]).to_pylist()
    tick = next(r["tick"] for r in rows if r["traj_m"][-3] > 1.5)
    return f"{path.stem}_{tick:06d}"


def test_draw_sample_writes_the_frame_with_its_trajectory(build: Path, tmp_path: Path):
    key = _a_moving_sample_key(build)
    out = draw_sample(build, key, tmp_path / "sample.png")
    png = out.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[1] == 352 * SCALE and image.shape[0] > 128 * SCALE
    # the trajectory's colour is on the frame (BGR in the decoded PNG)
    frame = image[: 128 * SCALE]
    assert (np.abs(frame.astype(int) - TRUTH_RGB[::-1]).sum(-1) < 30).sum() > 50
    assert draw_sample(build, key, tmp_path / "again.png").read_bytes() == png  # deterministic


def test_draw_sample_draws_a_pair_at_its_tick_plan_and_masked_correction(build: Path, tmp_path: Path):
    """A preference pair at the sample's tick: x- (straight ahead) and x+ (to the left, valid for its
    first 10 waypoints) are drawn in their colours; x+'s masked waypoints are not."""
    root = tmp_path / "b"
    shutil.copytree(build, root)
    key = _a_moving_sample_key(root)
    episode_id, tick = key.rsplit("_", 1)
    e = next(r for r in _episodes(root) if r["episode_id"] == episode_id)
    ahead = np.zeros((20, 3))
    ahead[:, 0] = 0.2 * np.arange(1, 21)
    left = ahead.copy()
    left[:, 1] = 0.1 * np.arange(1, 21)
    left[10:] = 50.0  # after the hand-back: masked, so never drawn (it would land far off to the left)
    pair = {
        "pair_id": f"{episode_id}_0_{tick}",
        "episode_id": episode_id,
        "tick": int(tick),
        "t_ns": 0,
        "intervention_index": 0,
        "robot_instance": e["robot_instance"],
        "dataset_id": e["dataset_id"],
        "embodiment_id": e["embodiment_id"],
        "x_plus_m": left.ravel().tolist(),
        "x_plus_valid": [True] * 10 + [False] * 10,
        "x_minus_m": ahead.ravel().tolist(),
        "h_plus": 0,
        "h_minus": 1,
        "plan_age_ns": 0,
        "context_frames": [b"jpeg"] * 11,
    }
    (root / "preferences/pairs").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist([pair], schema=PREFERENCE_PAIRS), root / "preferences/pairs/log.parquet")
    image = cv2.imdecode(np.frombuffer(draw_sample(root, key, tmp_path / "p.png").read_bytes(), np.uint8), 1)
    frame = image[: 128 * SCALE].astype(int)
    geometry = load_views(root)[episode_id]
    for colour, traj, n in ((PLAN_RGB, ahead, 20), (HUMAN_RGB, left[:10], 10)):
        uv, inside = geometry.project_base_points(np.column_stack([traj[:, :2], np.zeros(n)]))
        assert inside.sum() >= 5
        u, v = np.round((uv[inside][-1] + 0.5) * SCALE - 0.5).astype(int)  # the last dot, drawn on top
        assert tuple(frame[v, u]) == colour[::-1]
    masked = Overlay("x+", HUMAN_RGB, left, np.array(pair["x_plus_valid"]))
    segments, uv, _ = ground_segments(geometry, masked)
    valid_uv = geometry.project_base_points(np.column_stack([left[:10, :2], np.zeros(10)]))[0]
    assert np.array_equal(uv, valid_uv) and len(segments) <= 10  # nothing toward the masked (50, 50)
    legend = cv2.cvtColor(image[128 * SCALE :], cv2.COLOR_BGR2GRAY)
    assert (legend < 200).sum() > 200  # the legend strip has text in it


def test_draw_sample_rejects_unknown_keys_saying_how_to_find_them(build: Path, tmp_path: Path):
    episode = sorted((build / "samples").glob("*.parquet"))[0].stem
    with pytest.raises(UnknownSample, match=r"no sample '.*_999999'.*samples/<episode_id>\.parquet.*e\.g\. ") as info:
        draw_sample(build, f"{episode}_999999", tmp_path / "x.png")
    example = str(info.value).split("e.g. ")[1].split(",")[0].split(")")[0]
    draw_sample(build, example, tmp_path / "example.png")  # the keys it suggests exist
    with pytest.raises(UnknownSample, match=r"not a sample key: 'not-a-key' \(a sample key is <episode_id>_<tick:06d>"):
        draw_sample(build, "not-a-key", tmp_path / "x.png")
    with pytest.raises(UnknownSample, match="no sample"):
        draw_sample(build, "0000000000000000_000010", tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def _smallest_hashes(root: Path, episodes, dataset: str, n: int, seed: int) -> list[str]:
    """The keys of the ``n`` samples with a frame of smallest seeded hash (independently of the report)."""
    rows = []
    for e in episodes.filter(episodes["dataset"] == dataset)["episode_id"].to_list():
        ticks = set(pq.read_table(root / "samples" / f"{e}.parquet", columns=["tick"])["tick"].to_pylist())
        framed = ticks & set(pq.read_table(root / "frames" / f"{e}.parquet", columns=["tick"])["tick"].to_pylist())
        ordered = np.array(sorted(framed), np.int64)
        rows += [(int(h), e, int(t)) for h, t in zip(tick_hashes(seed, e, ordered), ordered)]
    return sorted(f"{e}_{t:06d}" for _, e, t in sorted(rows)[:n])


def test_gallery_section_picks_real_samples_with_a_seed(build: Path):
    """Per dataset, the 4 samples with a frame of smallest hash of (episode_id, tick), seeded."""
    names = rd.Names.from_registry(packaged_registry())
    episodes = rd.per_episode(build, names)
    picks = _smallest_hashes(build, episodes, "fleet", 4, GALLERY_SEED)
    assert len(set(picks)) == 4 and picks != _smallest_hashes(build, episodes, "fleet", 4, GALLERY_SEED + 1)
    section = gallery_section(build, names, dataset_colours(names), episodes)
    assert {p.name for p in section.plots} == {"samples_fleet", "samples_scand_jackal"}  # no anchors, no pairs here
    listing = next(d.df for d in section.data if d.name == "picks")
    samples = {
        f"{f.stem}_{t:06d}" for f in (build / "samples").glob("*.parquet") for t in pq.read_table(f)["tick"].to_pylist()
    }
    assert listing.height == 8 and set(listing["key"]) <= samples and listing["lens_known"].all()
    assert (listing["truth_in_view"] > 0).all()
    assert section.summary["samples"]["fleet"] == picks
    assert section.summary["samples"]["scand_jackal"] == _smallest_hashes(
        build, episodes, "scand_jackal", 4, GALLERY_SEED
    )
