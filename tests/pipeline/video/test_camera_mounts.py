"""Camera mounts from the spec for any calibration format, and the view-coverage quarantine.

A ROS camera_info calibration (the GND sample's) carries no mount. Onboarded with the mount given on
the spec's source entry, its view sees the image everywhere (coverage 1) and the trajectory lands in
the view; the same log and calibration without it is taken as a level camera under the default
15-degree view, which looks below the image's bottom edge: its frames become ``low_view_coverage``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.dags.manifest import validate_build
from fleetdata.dags.params import ParamError, check_params
from fleetdata.dags.spec import SpecError, load_spec
from fleetdata.pipeline.report.gallery import BOUNDARY_RGB, SCALE, draw_overlays, frame_rgb, load_views, truth_overlay
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.pipeline.sample_data.releases import gnd
from fleetdata.pipeline.video.undistort import valid_boundary
from fleetdata.schemas import layout
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.shard_format import sample_key
from fleetdata.schemas.view import ViewGeometry, views_from_document
from tests.builds import ALL_TRAIN, source, write_spec

GND = packaged_registry().datasets["gnd"]
MOUNT = {"x_m": 0.18, "z_m": 0.45, "pitch_rad": 0.10}  # the GND sample camera's true mount


def _dataset(dataset_id: int) -> dict:
    """GND's entry as a new user writes it for a camera_info calibration: no mount, no view pitch."""
    return {
        "id": dataset_id,
        "adapter": "ros1_bag",
        "embodiment": GND.embodiment,
        "topics": {role: list(names) for role, names in GND.topics.items()},
        "camera": {"model": "pinhole_radtan", "rate_hz": 30, "encoding": "jpeg", "calibration": "per_instance"},
    }


def _mounts(root: Path, cameras: dict[str, dict | None]) -> dict:
    """Spec overrides: the GND sample log under ``root`` once per entry of ``cameras``, each its own
    dataset (``_dataset``) with that source ``camera`` (None: none given), every episode in train."""
    sources = []
    for name, camera in cameras.items():
        fields = {} if camera is None else {"camera": camera}
        cal = "gnd/camera_info/{robot_instance}.yaml"
        sources.append(source(name, root, glob="gnd/*.bag", robot_instance=gnd.ROBOT, calibration=cal, **fields))
    datasets = {name: _dataset(1000 + i) for i, name in enumerate(cameras)}
    return {"name": "camera_info_mounts", "datasets": datasets, "sources": sources, "params": ALL_TRAIN}


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gnd")
    generate(SampleDataConfig(out=out, seed=0, minutes=0.2, width=320, height=180, datasets=("gnd",)), progress=False)
    return out


@pytest.fixture(scope="module")
def build(sample: Path, tiny_build) -> Path:
    mounted = {"mount": MOUNT, "view_pitch_down_deg": 5}
    tilted = {"mount": {"z_m": 0.45, "pitch_rad": 0.10}}  # under the default 15-degree view: 98.8 % seen
    cameras = {"gnd_mounted": mounted, "gnd_level": None, "gnd_tilted": tilted}
    _, out, report = tiny_build(workers=1, **_mounts(sample, cameras))
    assert not report.failed, report.failed
    return out


def _views(build: Path, dataset: str) -> dict[str, ViewGeometry]:
    doc = build / layout.VIDEO_VIEWS.format(source=layout.source_slug(dataset, "gnd/gmu_000.bag"))
    return views_from_document(json.loads(doc.read_text()), str(doc))


def _episodes(build: Path, dataset: str) -> list[str]:
    rows = pq.read_table(build / "episodes.parquet", columns=["episode_id", "dataset"]).to_pylist()
    return [r["episode_id"] for r in rows if r["dataset"] == dataset]


def test_a_spec_given_mount_gives_full_coverage_and_draws_the_trajectory(build: Path):
    assert validate_build(build) == []
    views = _views(build, "gnd_mounted")
    assert views and {v.coverage for v in views.values()} == {1.0}
    assert all(v.lens_base_m == pytest.approx((0.18, 0.0, 0.45)) and v.valid_boundary == () for v in views.values())
    drawn = []
    for ep in _episodes(build, "gnd_mounted"):
        samples = pq.read_table(build / f"samples/{ep}.parquet", columns=["tick", "traj_m"]).to_pylist()
        # samples heading on into the 55-degree view: a stop or a sharp turn keeps the future within
        # the 1.6 m of ground under the view's bottom edge, or beside the view
        ends = {s["tick"]: np.reshape(s["traj_m"], (-1, 3))[-1, :2] for s in samples}
        ahead = [s for s in samples if ends[s["tick"]][0] > 2.5 and abs(ends[s["tick"]][1]) < ends[s["tick"]][0] / 3]
        for s in ahead[:: max(1, len(ahead) // 8)]:
            rgb = frame_rgb(build, ep, s["tick"])
            assert rgb is not None
            _, visible = draw_overlays(rgb, load_views(build)[ep], [truth_overlay(s["traj_m"])])
            drawn.append(visible[0])
    assert drawn and min(drawn) > 0, drawn  # every checked sample's future lands inside the view
    reasons = {q["reason"] for q in pq.read_table(build / "quarantine.parquet").to_pylist() if q["episode_id"] in views}
    assert "low_view_coverage" not in reasons, reasons


def test_the_same_calibration_without_a_mount_is_quarantined_for_coverage(build: Path):
    views = _views(build, "gnd_level")
    assert views and all(0.75 < v.coverage < 0.85 for v in views.values()), views
    assert all(v.lens_base_m is None and v.valid_boundary for v in views.values())
    rows = [q for q in pq.read_table(build / "quarantine.parquet").to_pylist() if q["reason"] == "low_view_coverage"]
    episodes = _episodes(build, "gnd_level")
    assert {q["episode_id"] for q in rows} == set(episodes)
    assert all(q["source"] == "gnd/gmu_000.bag" and "gnd/gmu_000.bag" in q["detail"] for q in rows)
    assert all("80.2%" in q["detail"] and "min_view_coverage 0.9" in q["detail"] for q in rows), rows[0]["detail"]
    for ep in episodes:  # no frame, so no shard sample
        assert pq.read_table(build / f"frames/{ep}.parquet").num_rows == 0
    ids = set()
    for part in (build / "parquet").rglob("*.parquet"):
        ids |= set(pq.read_table(part, columns=["dataset_id"]).column("dataset_id").to_pylist())
    assert ids == {1000, 1002}


def test_the_boundary_is_the_edge_between_seeing_and_black_pixels(build: Path):
    """A level camera under a 15-degree view looks past the image's bottom edge and its lower corners:
    the recorded edge runs from side to side below the view's top, which is no part of it (a pinhole's
    image edges are straight lines in a pinhole view: 4 points, the sides and the bottom)."""
    for view in _views(build, "gnd_level").values():
        ((first, *_, last),) = view.valid_boundary
        u, v = np.asarray(view.valid_boundary[0]).T
        assert (first[0], last[0]) == (-0.25, view.width_px - 0.75) and v.min() > 0 and v.max() > 0.75 * view.height_px


def test_valid_boundary_of_synthetic_masks():
    h, w = 256, 704  # a 352x128 view at 2x2 samples per pixel
    rows, cols = np.mgrid[0:h, 0:w]
    (band,) = valid_boundary(rows < 200, 2)  # the top 100 view rows see: one line across
    u, v = np.asarray(band).T
    assert np.allclose(v, 99.25) and (u.min(), u.max()) == (-0.25, 351.25)
    (ring,) = valid_boundary(np.hypot(rows - 127.5, cols - 351.5) < 100, 2)  # a lens circle inside
    ring = np.asarray(ring)
    assert (ring[0] == ring[-1]).all() and np.allclose(np.hypot(ring[:, 1] - 63.75, ring[:, 0] - 175.75), 49.5, atol=1)
    arcs = valid_boundary(np.hypot(rows - 127.5, cols - 351.5) < 300, 2)  # cut by the top and bottom
    assert len(arcs) == 2 and all(np.ptp(np.asarray(a)[:, 1]) > 100 for a in arcs)
    assert valid_boundary(np.ones((h, w), bool), 2) == () == valid_boundary(np.zeros((h, w), bool), 2)


def test_show_and_the_gallery_draw_the_valid_pixel_boundary(build: Path):
    """draw_overlays (fleetdata show's and the gallery's drawing) outlines where the image ends."""
    view = next(iter(_views(build, "gnd_level").values()))
    image, visible = draw_overlays(np.zeros((view.height_px, view.width_px, 3), np.uint8), view, [])
    rows, _ = np.nonzero(np.abs(image.astype(int) - BOUNDARY_RGB).sum(axis=-1) < 60)
    assert visible == [] and len(rows) > SCALE * view.width_px, len(rows)  # a line across the frame
    assert rows.min() > SCALE * 0.15 * view.height_px  # below the top: the image's own edge is not drawn
    mounted = next(iter(_views(build, "gnd_mounted").values()))
    image, _ = draw_overlays(np.zeros((view.height_px, view.width_px, 3), np.uint8), mounted, [])
    assert not image.any()  # full coverage: nothing drawn


def test_fleetdata_show_outlines_the_valid_pixels_below_full_coverage(build: Path, tmp_path: Path, capsys):
    from fleetdata.cli import main

    (view,) = _views(build, "gnd_tilted").values()
    assert 0.98 < view.coverage < 1 and view.valid_boundary
    (ep,) = _episodes(build, "gnd_tilted")
    tick = pq.read_table(build / f"samples/{ep}.parquet", columns=["tick"]).column("tick")[0].as_py()
    png = tmp_path / "show.png"
    assert main(["show", str(build), sample_key(ep, tick), "--out", str(png)]) == 0
    image = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    frame = image[: SCALE * view.height_px]  # the drawn frame, above the legend strip
    rows, _ = np.nonzero(np.abs(frame.astype(int) - BOUNDARY_RGB).sum(axis=-1) < 60)
    # the view looks past the image's lower corners: two cuts there, from the sides to the bottom
    assert len(view.valid_boundary) == 2 and len(rows) > SCALE * view.height_px and rows.min() > SCALE * 0.25 * 128
    assert "show.png" in capsys.readouterr().out


def _spec_error(tmp_path: Path, sample_root: Path, camera) -> str:
    with pytest.raises(SpecError) as exc:
        load_spec(write_spec(tmp_path, **_mounts(sample_root, {"gnd_x": camera})))
    message = str(exc.value)
    assert "\n" not in message and "sources[0].camera" in message, message
    return message


@pytest.mark.parametrize(
    ("camera", "says"),
    [
        ({"model": "opencv_fisheye"}, "unknown key(s) ['model']"),
        ({"mount": {"x_m": 0.1}}, "mount must map z_m"),
        ({"mount": {"z_m": "high"}}, "mount must map z_m"),
        ({"view_pitch_down_deg": 95}, "view_pitch_down_deg must be a number in (-90, 90)"),
        ({"view_hfov_deg": True}, "view_hfov_deg must be a number in (0, 180)"),
        ("down", "must be a mapping"),
    ],
)
def test_a_bad_source_camera_is_a_one_line_spec_error(tmp_path: Path, camera, says: str):
    assert says in _spec_error(tmp_path, tmp_path, camera)


def test_a_source_camera_replaces_the_datasets_mount_and_view(tmp_path: Path):
    spec = load_spec(write_spec(tmp_path, **_mounts(tmp_path, {"gnd_x": {"mount": {"z_m": 1.2}, "view_hfov_deg": 70}})))
    camera = spec.sources[0].camera
    assert camera.mount == {"z_m": 1.2} and camera.view_hfov_deg == 70 and camera.model == "pinhole_radtan"


def test_min_view_coverage_is_a_checked_param():
    assert check_params({"video": {"min_view_coverage": 0.5}})
    with pytest.raises(ParamError, match=r"params.video.min_view_coverage: must be in \[0, 1\]"):
        check_params({"video": {"min_view_coverage": 1.5}})
