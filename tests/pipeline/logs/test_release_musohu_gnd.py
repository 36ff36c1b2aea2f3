"""MuSoHu and GND, both ROS1 bags read by the bag reader, against the sample generator's truth.

MuSoHu's odometry is a helmet's: its orientation turns with the head (the sample adds +-35-55 deg
head turns to the body heading), so the dataset's ``heading: travel`` takes the heading from the
direction of travel; the tests compare it with the truth's BODY heading and show that the pose's
own yaw would be far off. GND: a Jackal's /odometry/filtered at 50 Hz and NavSatFix GPS, whose
fixes must give GPS goals. Both cameras are distortion-free pinholes given as camera_info YAML.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from rosbags.highlevel import AnyReader

from fleetdata.dags.manifest import validate_build
from fleetdata.pipeline.ingest.heading import travel_heading
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.labels.stage import label_episode
from fleetdata.pipeline.sample_data.generate import _posts_clear_of_path, generate, plan_logs
from fleetdata.pipeline.sample_data.jobs import SampleDataConfig
from fleetdata.pipeline.sample_data.logs import synthesize_log
from fleetdata.pipeline.sample_data.releases import gnd, musohu
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.scene import make_scene
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.pipeline.video.calibration import load_calibration
from fleetdata.pipeline.video.camera import CameraMount
from fleetdata.pipeline.video.stage import dataset_view, packaged_mount, undistort_log
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef
from tests.builds import ALL_TRAIN, source
from tests.faults import truncate

REGISTRY = packaged_registry()
CFG = dict(seed=0, minutes=0.34, width=320, height=180, datasets=("musohu", "gnd"))
LOGS = {
    "musohu": (musohu.BAG, musohu.NAME, musohu.ROBOT),
    "gnd": (gnd.BAG, gnd.NAME, gnd.ROBOT),
}


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("musohu_gnd")
    generate(SampleDataConfig(out=out, **CFG), progress=False)
    return out


def _ref(root: Path, dataset: str, path: Path | None = None) -> SourceRef:
    rel, _, robot = LOGS[dataset]
    cal = root / f"{dataset}/camera_info/{robot}.yaml"
    return SourceRef(path or root / rel, rel, dataset, robot, cal)


def _ingest(root: Path, dataset: str, path: Path | None = None, datasets=None):
    return ingest_log(_ref(root, dataset, path), datasets or REGISTRY.datasets, REGISTRY.embodiments)


def _yaw_err_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


def test_the_bags_have_the_release_topics_and_camera_info(sample: Path):
    expect = {
        "musohu": {
            musohu.IMAGE_TOPIC: "sensor_msgs/msg/CompressedImage",
            musohu.INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
            musohu.ODOM_TOPIC: "nav_msgs/msg/Odometry",
        },
        "gnd": {
            gnd.IMAGE_TOPIC: "sensor_msgs/msg/CompressedImage",
            gnd.INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
            gnd.ODOM_TOPIC: "nav_msgs/msg/Odometry",
            gnd.GPS_TOPIC: "sensor_msgs/msg/NavSatFix",
        },
    }
    for dataset, (rel, name, robot) in LOGS.items():
        cal = load_calibration(sample / f"{dataset}/camera_info/{robot}.yaml")
        truth_cam = json.loads((sample / f"truth/{name}.json").read_text())["calibration"]["camera"]
        assert cal.format == "camera_info_yaml" and cal.mount is None
        assert cal.camera.to_dict() == pytest.approx(truth_cam)
        with AnyReader([sample / rel]) as reader:
            assert {c.topic: c.msgtype for c in reader.connections} == expect[dataset]
            info_conn = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/CameraInfo"]
            _, _, raw = next(reader.messages(connections=info_conn))
            info = reader.deserialize(raw, info_conn[0].msgtype)
        assert (info.width, info.height, info.distortion_model) == (cal.camera.width, cal.camera.height, "plumb_bob")
        assert np.allclose(info.K.reshape(3, 3), cal.camera.K) and not np.any(info.D)


def test_gnd_poses_and_gps_match_the_truth(sample: Path):
    result = _ingest(sample, "gnd")
    assert result.quarantine.num_rows == 0
    (tl,) = result.timelines.values()
    truth = load_true_poses(sample / f"truth/{gnd.NAME}.poses.parquet")
    t = tl["t_ns"].to_numpy()
    x, y, yaw = truth.at(t)
    # 50 Hz odometry of exact poses: linear interpolation of the arcs stays far under 1 mm, and
    # under 0.01 deg where the yaw rate ramps (measured: 0.08 mm, 0.0084 deg).
    assert np.hypot(tl["x_m"].to_numpy() - x, tl["y_m"].to_numpy() - y).max() < 1e-3
    assert _yaw_err_deg(tl["yaw_rad"].to_numpy(), yaw).max() < 0.01
    lat = tl["lat_deg"].to_numpy()
    assert 0.8 < np.isfinite(lat).mean() < 0.95  # the 2 s outage has no fix


def test_musohu_heading_follows_travel_not_the_head(sample: Path):
    result = _ingest(sample, "musohu")
    assert result.quarantine.num_rows == 0
    (tl,) = result.timelines.values()
    truth = load_true_poses(sample / f"truth/{musohu.NAME}.poses.parquet")
    t = tl["t_ns"].to_numpy()
    x, y, body_yaw = truth.at(t)
    v, w = truth.velocity_at(t)
    assert np.hypot(tl["x_m"].to_numpy() - x, tl["y_m"].to_numpy() - y).max() < 1e-3  # measured 0.16 mm
    walking = v > 0.5
    assert walking.mean() > 0.5
    err = _yaw_err_deg(tl["yaw_rad"].to_numpy(), body_yaw)[walking]
    # Exact on arcs at constant speed and turn rate; the 1 s window lags turn-rate ramps
    # (2.5 rad/s^2 here) by up to ~alpha h^2 / 10: measured max 2.4 deg, median 6e-6 deg.
    assert err.max() < 3.0 and np.median(err) < 0.05
    # Velocities derived from the travel headings: the body's forward speed and turn rate.
    assert np.abs(tl["v_mps"].to_numpy() - v)[walking].max() < 0.05
    assert np.abs(tl["w_radps"].to_numpy() - w)[walking].max() < 0.3
    # The same bag read with the pose's own yaw is the head's: off by the head turns.
    as_pose = {**REGISTRY.datasets, "musohu": dataclasses.replace(REGISTRY.datasets["musohu"], heading="pose")}
    (head_tl,) = _ingest(sample, "musohu", datasets=as_pose).timelines.values()
    head_err = _yaw_err_deg(head_tl["yaw_rad"].to_numpy(), truth.at(head_tl["t_ns"].to_numpy())[2])
    assert head_err.max() > 30.0 and np.median(head_err) > 10.0


def test_travel_heading_rejects_walking_sway_and_holds_when_standing():
    rng = np.random.default_rng(0)
    t_ns = np.arange(900, dtype=np.int64) * (10**9 // 30) + rng.integers(-500_000, 500_000, 900)
    t_s = t_ns / 1e9
    forward = np.where(t_s < 20, 1.3 * t_s, 26.0)  # walks 20 s, then stands for 10 s
    sway = 0.02 * np.sin(2 * np.pi * 0.9 * t_s)  # the head's lateral sway, one stride per ~1.1 s
    c, s = np.cos(0.7), np.sin(0.7)
    x = c * forward - s * sway + rng.normal(0, 0.003, len(t_s))
    y = s * forward + c * sway + rng.normal(0, 0.003, len(t_s))
    head = 0.7 + 0.8 * np.sin(2 * np.pi * t_s / 4)  # what the pose's yaw says
    x[100] = np.nan
    heading = travel_heading(t_ns, x, y, head)
    assert np.isnan(heading[100]) and np.isfinite(np.delete(heading, 100)).all()
    walking = (t_s > 1) & (t_s < 19) & np.isfinite(heading)
    assert np.degrees(np.abs(heading[walking] - 0.7)).max() < 3.0  # measured 2.1 deg
    # Standing (sway and jitter only): the heading is held, not read off the jitter.
    assert np.degrees(np.abs(heading[t_s > 21] - 0.7)).max() < 3.0
    assert np.allclose(heading[t_s > 21], heading[np.flatnonzero(t_s > 21)[0]])
    # A shuffled copy gives the same per-pose answer.
    p = rng.permutation(len(t_ns))
    assert np.allclose(travel_heading(t_ns[p], x[p], y[p], head[p]), heading[p], equal_nan=True)


def _scene_renderer(sample: Path, dataset: str, camera, mount: CameraMount):
    """The generator's scene of this log (as run_job builds it), seen through ``camera`` at ``mount``."""
    (job,) = [j for j in plan_logs(SampleDataConfig(out=sample, **CFG)) if j.spec.dataset == dataset]
    truth = synthesize_log(job.spec)
    xs, ys = truth.poses.x_m, truth.poses.y_m
    scene = make_scene(
        np.random.default_rng(list(job.spec.seed) + [7]), (xs.min() - 40, ys.min() - 40, xs.max() + 40, ys.max() + 40)
    )
    scene = dataclasses.replace(scene, posts=_posts_clear_of_path(scene.posts, xs, ys))
    return job, truth, Renderer(camera, mount, scene)


@pytest.mark.parametrize("dataset", ["musohu", "gnd"])
def test_frames_show_the_scene_from_the_camera(sample: Path, tmp_path: Path, dataset: str):
    """Every tick gets its 352x128 frame, and it matches the scene rendered straight into the
    target view from where the camera was (the head's yaw for MuSoHu) better than from elsewhere."""
    ds = REGISTRY.datasets[dataset]
    ref = _ref(sample, dataset)
    ((ep_id, tl),) = sorted(_ingest(sample, dataset).timelines.items())
    result = undistort_log(ref.path, ds, [(ep_id, tl)], ref.calibration, None, tmp_path, source=ref.source)
    assert result.problems == []
    rows = pq.read_table(result.paths[ep_id]).to_pylist()
    assert len(rows) == tl.num_rows == int((tl["frame_index"].to_numpy() >= 0).sum())
    mount = packaged_mount(ds)
    view = dataset_view(ds, load_calibration(ref.calibration).with_mount(mount))
    level = CameraMount(mount.x_m, mount.y_m, mount.z_m, pitch_rad=np.radians(view.pitch_down_deg))
    job, truth, oracle = _scene_renderer(sample, dataset, view.camera, level)
    turn = musohu.HeadTurns.of(job.spec) if dataset == "musohu" else (lambda t: np.zeros(len(t)))
    right, wrong = [], []
    for k in range(20, len(rows) - 20, len(rows) // 6):
        stamp = int(truth.camera.stamp_ns[int(tl["frame_index"][k].as_py())])
        x, y, yaw = truth.poses.at(stamp)
        yaw_cam = float(yaw + turn(np.array([stamp]))[0])
        got = cv2.imdecode(np.frombuffer(rows[k]["jpeg"], np.uint8), cv2.IMREAD_COLOR)
        t_s = (stamp - truth.spec.t0_ns) * 1e-9
        # Compared at a quarter size: the source cameras are coarser than the view (width 320 sample).
        small = lambda img: cv2.resize(img, (88, 32), interpolation=cv2.INTER_AREA)  # noqa: E731
        right.append(cv2.PSNR(small(got), small(oracle.render(float(x), float(y), yaw_cam, t_s))))
        wrong.append(cv2.PSNR(small(got), small(oracle.render(float(x), float(y), yaw_cam + 0.35, t_s))))
    assert min(right) > 20.0 and np.median(right) > np.median(wrong) + 3.0, (right, wrong)


def test_labels_have_gps_goals_for_gnd_and_follow_travel_for_musohu(sample: Path):
    for dataset in LOGS:
        result = _ingest(sample, dataset)
        ((row, (ep_id, timeline)),) = zip(result.episodes.to_pylist(), result.timelines.items())
        assert row["episode_id"] == ep_id
        samples = label_episode(row, timeline).samples.to_pylist()
        assert len(samples) > 200
        if dataset == "gnd":
            assert sum(s["goal_source"] == "gps" for s in samples) > len(samples) / 2
        else:
            assert {s["goal_source"] for s in samples} == {"odometry"}  # MuSoHu's suite has no GPS
            _check_musohu_labels(samples, load_true_poses(sample / f"truth/{musohu.NAME}.poses.parquet"))


@pytest.mark.slow
def test_a_build_of_both_validates(sample: Path, tiny_build):
    cal = "{dataset}/camera_info/{{robot_instance}}.yaml"
    sources = [
        source(d, sample, glob=f"{d}/*.bag", robot_instance=LOGS[d][2], calibration=cal.format(dataset=d)) for d in LOGS
    ]
    _, out, report = tiny_build("musohu_gnd", sources=sources, params=ALL_TRAIN, workers=1)
    assert not report.failed, report.failed
    assert validate_build(out) == []
    assert pq.read_table(out / "quarantine.parquet").num_rows == 0
    ids = {e["dataset_id"] for e in pq.read_table(out / "episodes.parquet").to_pylist()}
    assert ids == {REGISTRY.datasets[d].id for d in LOGS}
    assert list((out / "wds/train").glob("shard-*.tar"))


def _check_musohu_labels(samples: list[dict], truth) -> None:
    """The 4 s labels' final dtheta is the BODY's heading change (within the heading tolerance)."""
    errs = []
    for s in samples:
        t0 = s["t_ns"]
        traj = np.asarray(s["traj_m"]).reshape(-1, 3)
        t_end = t0 + 4 * 10**9
        if t_end > truth.t_end_ns:
            continue
        (_, _, yaw0), (_, _, yaw1) = truth.at(t0), truth.at(t_end)
        v0, _ = truth.velocity_at(t0)
        v1, _ = truth.velocity_at(t_end)
        if v0 > 0.5 and v1 > 0.5:
            errs.append(np.degrees(abs(traj[-1, 2] - (yaw1 - yaw0))))
    assert len(errs) > 50 and max(errs) < 5.0 and np.median(errs) < 0.5, (len(errs), max(errs))


def test_a_truncated_bag_keeps_what_came_before(sample: Path, tmp_path: Path):
    for dataset, (rel, _, _) in LOGS.items():
        cut = tmp_path / f"{dataset}_cut.bag"
        truncate(sample / rel, cut, 0.6)
        result = _ingest(sample, dataset, cut)
        reasons = [q["reason"] for q in result.quarantine.to_pylist()]
        assert "unreadable" in reasons, reasons
        kept = sum(t.num_rows for t in result.timelines.values())
        full = sum(t.num_rows for t in _ingest(sample, dataset).timelines.values())
        assert 0.35 * full < kept < 0.7 * full, (dataset, kept, full)


def test_a_missing_camera_info_quarantines_the_video_only(sample: Path, tmp_path: Path):
    root = tmp_path / "copy"
    shutil.copytree(sample / "gnd", root / "gnd", ignore=shutil.ignore_patterns("camera_info"))
    ref = _ref(root, "gnd")
    result = ingest_log(ref, REGISTRY.datasets, REGISTRY.embodiments)
    assert [q["reason"] for q in result.quarantine.to_pylist()] == ["missing_calibration"]


def test_regeneration_is_byte_identical(sample: Path, tmp_path: Path):
    again = tmp_path / "again"
    generate(SampleDataConfig(out=again, **CFG), progress=False)
    for module in (musohu, gnd):
        for rel in (module.BAG, module.calibration_path(module.ROBOT), f"truth/{module.NAME}.poses.parquet"):
            assert (again / rel).read_bytes() == (sample / rel).read_bytes(), rel
