"""NAVSIM / OpenScene end to end: the generated release (2 Hz frame-dict pickle + CAM_F0 JPEGs)
ingests against ground truth, reads as the devkit reads it, renders the scene through the release
calibration, survives its bad cases and builds to shards."""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import shutil
from dataclasses import replace
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.dags.fingerprints import source_fingerprint
from fleetdata.dags.manifest import validate_build
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.ingest.timeline import TimelineConfig, odom_gap_limit_ns
from fleetdata.pipeline.logs import open_log
from fleetdata.pipeline.logs.messages import BadMsg, ImageMsg, PoseMsg
from fleetdata.pipeline.logs.releases import release_companions
from fleetdata.pipeline.logs.releases.navsim import devkit_yaw, mount_from_extrinsic
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, _posts_clear_of_path, generate, plan_logs
from fleetdata.pipeline.sample_data.logs import synthesize_log
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.scene import make_scene
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.pipeline.video.calibration import calibration_from_document
from fleetdata.pipeline.video.camera import CameraMount
from fleetdata.pipeline.video.stage import dataset_view, undistort_log
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef
from tests.builds import ALL_TRAIN, source, write_spec

REGISTRY = packaged_registry()
NAVSIM = REGISTRY.datasets["navsim"]
LOG = "2021.05.12.22.00.38_veh-35_00016_00416"
REL = f"navsim/navsim_logs/mini/{LOG}.pkl"
BLOBS = "navsim/sensor_blobs/mini"
ROBOT = "nuplan-veh-35"
CFG = dict(seed=2, minutes=0.34, width=320, height=180, datasets=("navsim",))


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("navsim")
    generate(SampleDataConfig(out=out, **CFG), progress=False)
    return out


@pytest.fixture(scope="module")
def clean(release: Path) -> dict:
    result = ingest_log(_ref(release), REGISTRY.datasets, REGISTRY.embodiments)
    return {"result": result, "episodes": sorted(result.timelines.items())}


def _ref(root: Path, rel: str = REL) -> SourceRef:
    return SourceRef(root / rel, rel, "navsim", ROBOT, None)


def _frames(root: Path) -> list[dict]:
    return pickle.loads((root / REL).read_bytes())


def _copy(release: Path, tmp_path: Path) -> Path:
    shutil.copytree(release / "navsim", tmp_path / "navsim")
    return tmp_path


def _reasons(result) -> list[str]:
    return [q["reason"] for q in result.quarantine.to_pylist()]


def _truth_map_frame(root: Path, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True (x, y, yaw) at ``t_ns`` in the reader's frame: the map frame (odom -> ENU by the
    truth's transform) translated so the first frame's position is the origin."""
    meta = json.loads((root / f"truth/{LOG}.json").read_text())
    poses = load_true_poses(root / f"truth/{LOG}.poses.parquet")
    th, e0, n0 = (meta["odom_to_enu"][k] for k in ("theta_rad", "east_m", "north_m"))
    x, y, yaw = poses.at(np.concatenate([[meta["camera"]["stamp_ns"][0]], t_ns]))
    east, north = e0 + np.cos(th) * x - np.sin(th) * y, n0 + np.sin(th) * x + np.cos(th) * y
    return east[1:] - east[0], north[1:] - north[0], yaw[1:] + th


def test_the_generator_writes_the_openscene_layout(release: Path):
    frames = _frames(release)
    assert len(frames) == 40 and all(isinstance(f, dict) for f in frames)
    stamps_us = [f["timestamp"] for f in frames]
    assert all(isinstance(t, int) for t in stamps_us) and set(np.diff(stamps_us)) == {500_000}
    f = frames[0]
    assert f["ego2global_rotation"].shape == (4,) and f["can_bus"].shape == (18,)
    assert np.array_equal(f["ego2global_translation"], f["can_bus"][:3])
    assert sorted(f["cams"]) == sorted(["CAM_F0", "CAM_B0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2"])
    cam = f["cams"]["CAM_F0"]
    assert cam["cam_intrinsic"].shape == (3, 3) and cam["distortion"].shape == (5,)
    assert cam["sensor2lidar_rotation"].shape == (3, 3) and cam["sensor2lidar_translation"].shape == (3,)
    jpegs = sorted((release / BLOBS / LOG / "CAM_F0").glob("*.jpg"))
    assert sorted(f"{BLOBS}/{fr['cams']['CAM_F0']['data_path']}" for fr in frames) == sorted(
        p.relative_to(release).as_posix() for p in jpegs
    )
    assert cv2.imread(str(jpegs[0])).shape == (180, 320, 3)
    # The companion (what the fingerprint hashes with the pickle) is the log's CAM_F0 folder.
    assert release_companions("navsim", PurePosixPath(REL)) == (PurePosixPath(f"{BLOBS}/{LOG}/CAM_F0"),)


def test_ingest_matches_ground_truth_at_the_pose_times(release: Path, clean: dict):
    result = clean["result"]
    assert result.quarantine.num_rows == 0, result.quarantine.to_pylist()
    # One episode: the gap limit follows the 2 Hz pose period instead of splitting every 500 ms.
    (row,) = result.episodes.to_pylist()
    assert row["camera_rate_hz"] == 2.0 and row["odom_rate_hz"] == 2.0 and row["stamp_source"] == "header"
    assert row["frame_tolerance_ns"] == 250_000_000 and row["n_ticks"] >= 380
    tl = result.timelines[row["episode_id"]]
    t = tl["t_ns"].to_numpy()
    x, y, yaw = _truth_map_frame(release, t)
    ex, ey = tl["x_m"].to_numpy() - x, tl["y_m"].to_numpy() - y
    dyaw = np.degrees(np.angle(np.exp(1j * (tl["yaw_rad"].to_numpy() - yaw))))
    at_pose = tl["frame_offset_ns"].to_numpy() == 0  # every 10th tick is a frame / pose time
    assert at_pose.sum() == 40
    assert np.hypot(ex, ey)[at_pose].max() < 1e-3 and np.abs(dyaw)[at_pose].max() < 0.01
    # Between the 2 Hz poses the tick is on the chord of the car's arc: measured about 7 cm / 0.5 deg.
    assert np.hypot(ex, ey).max() < 0.25 and np.abs(dyaw).max() < 1.5
    # Each tick points at its nearest frame (half a period at most); frame i is at t0 + i * 500 ms.
    fi = tl["frame_index"].to_numpy().astype(np.int64)
    off = tl["frame_offset_ns"].to_numpy()
    assert np.abs(off).max() <= 250_000_000
    stamps = np.array(json.loads((release / f"truth/{LOG}.json").read_text())["camera"]["stamp_ns"])
    assert np.array_equal(stamps[fi] - t, off)
    # The release's own forward speed, interpolated.
    v_true = load_true_poses(release / f"truth/{LOG}.poses.parquet").velocity_at(t)[0]
    assert np.abs(tl["v_mps"].to_numpy() - v_true)[at_pose].max() < 1e-6


def test_reader_reads_as_the_devkit_does(release: Path):
    """What navsim's ``Scene._build_ego_status`` / ``Cameras.from_camera_dict`` compute, with the
    devkit's own quaternion library (the devkit needs nuplan-devkit: not installable here)."""
    pyquaternion = pytest.importorskip("pyquaternion")
    frames = _frames(release)
    with open_log(release / REL, REL, NAVSIM) as log:
        records = list(log.read({"odom": "ego_pose", "image": "CAM_F0"}))
    poses = [r for role, r in records if role == "odom"]
    images = [r for role, r in records if role == "image"]
    assert len(poses) == len(images) == len(frames)
    x0, y0 = frames[0]["ego2global_translation"][:2]
    for f, pose, image in zip(frames, poses, images, strict=True):
        assert isinstance(pose, PoseMsg) and isinstance(image, ImageMsg)
        heading = pyquaternion.Quaternion(*f["ego2global_rotation"]).yaw_pitch_roll[0]
        assert abs(pose.yaw_rad - heading) < 1e-12
        assert pose.header_ns == image.header_ns == f["timestamp"] * 1000
        assert abs(pose.x_m - (f["ego2global_translation"][0] - x0)) < 1e-9
        assert abs(pose.y_m - (f["ego2global_translation"][1] - y0)) < 1e-9
        assert image.data == (release / BLOBS / f["cams"]["CAM_F0"]["data_path"]).read_bytes()
    # The devkit's heading is pyquaternion's z-y'-x'' yaw, not the REP-103 ZYX one: with pitch and
    # roll they differ, and the reader follows the devkit.
    q = pyquaternion.Quaternion(axis=[0, 0, 1], radians=0.7) * pyquaternion.Quaternion(axis=[0, 1, 0], radians=0.05)
    q = q * pyquaternion.Quaternion(axis=[1, 0, 0], radians=0.04)
    assert abs(devkit_yaw(q.elements) - q.yaw_pitch_roll[0]) < 1e-12 and abs(devkit_yaw(q.elements) - 0.7) > 5e-4


def test_release_calibration_projects_as_the_devkit_does(release: Path):
    """navsim/visualization/camera.py ``_transform_pcs_to_images`` projects ego-frame points (the
    merged point cloud is in the ego frame) with sensor2lidar_* and the bare K; our camera and mount
    from ``release_calibration()`` must put the same point on the same pixel (distortion aside)."""
    cam = _frames(release)[0]["cams"]["CAM_F0"]
    with open_log(release / REL, REL, NAVSIM) as log:
        cal = calibration_from_document(log.release_calibration(), "release")
    truth = json.loads((release / f"truth/{LOG}.json").read_text())["calibration"]
    assert cal.camera.to_dict() == pytest.approx(truth["camera"], abs=1e-9)
    assert cal.mount.to_dict() == pytest.approx(truth["mount"], abs=1e-9)
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(5, 60, 200), rng.uniform(-10, 10, 200), rng.uniform(-1, 4, 200)], axis=1)
    # The devkit's lidar2img, verbatim in numpy.
    r, t = cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"]
    lidar2cam_r = np.linalg.inv(r)
    lidar2cam_rt = np.eye(4)
    lidar2cam_rt[:3, :3] = lidar2cam_r.T
    lidar2cam_rt[3, :3] = -(t @ lidar2cam_r.T)
    viewpad = np.eye(4)
    viewpad[:3, :3] = cam["cam_intrinsic"]
    img = (viewpad @ lidar2cam_rt.T @ np.concatenate([pts, np.ones((len(pts), 1))], 1).T).T
    devkit_uv = img[:, :2] / img[:, 2:3]
    # Ours: base (ego) -> optical by the mount, then the lens without distortion.
    T = cal.mount.T_base_optical()
    optical = (pts - T[:3, 3]) @ T[:3, :3]
    pinhole = replace(cal.camera, k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0)
    ours, valid = pinhole.project(optical)
    assert valid.sum() > 50 and np.abs(ours - devkit_uv)[valid].max() < 1e-6
    # With the distortion: OpenCV plumb_bob (nuPlan's coefficients are cv2's k1, k2, p1, p2, k3).
    rvec, _ = cv2.Rodrigues(T[:3, :3].T)
    cv_uv, _ = cv2.projectPoints(pts, rvec, -T[:3, :3].T @ T[:3, 3], cam["cam_intrinsic"], cam["distortion"])
    uv, valid = cal.camera.project(optical)
    assert valid.sum() > 50 and np.abs(uv - cv_uv.reshape(-1, 2))[valid].max() < 1e-6
    # The extrinsic -> mount conversion round-trips any mount.
    m = CameraMount(1.2, -0.3, 1.7, 0.02, -0.05, 0.3)
    back = mount_from_extrinsic(m.T_base_optical()[:3, :3], m.T_base_optical()[:3, 3])
    assert back.to_dict() == pytest.approx(m.to_dict(), abs=1e-12)


def test_frames_render_the_scene_through_the_release_calibration(release: Path, clean: dict, tmp_path: Path):
    ((ep_id, timeline),) = clean["episodes"]
    result = undistort_log(release / REL, NAVSIM, clean["episodes"], None, None, tmp_path, source=REL)
    assert result.problems == []
    rows = pq.read_table(result.paths[ep_id]).to_pylist()
    assert len(rows) == timeline.num_rows  # every tick has its (repeated 2 Hz) frame
    # The renderer's own picture of the same view, at the same lens centre, from the truth.
    (job,) = plan_logs(SampleDataConfig(out=release, **CFG))
    truth = synthesize_log(job.spec)
    xs, ys = truth.poses.x_m, truth.poses.y_m
    scene = make_scene(
        np.random.default_rng([*job.spec.seed, 7]), (xs.min() - 40, ys.min() - 40, xs.max() + 40, ys.max() + 40)
    )
    scene = replace(scene, posts=_posts_clear_of_path(scene.posts, xs, ys))
    view = dataset_view(NAVSIM, calibration_from_document({"camera": job.calibration["camera"]}, "truth"))
    assert view.view_id == result.view_id and view.pitch_down_deg == 5.0
    m = CameraMount.from_dict(job.calibration["mount"])
    reference = Renderer(view.camera, CameraMount(m.x_m, m.y_m, m.z_m, 0.0, math.radians(view.pitch_down_deg)), scene)
    fi = timeline["frame_index"].to_numpy()
    psnr = []
    for row in rows[::20]:
        t_ns = int(truth.camera.stamp_ns[fi[row["tick"]]])
        x, y, yaw = truth.poses.at(t_ns)
        ours = cv2.imdecode(np.frombuffer(row["jpeg"], np.uint8), cv2.IMREAD_COLOR)
        psnr.append(cv2.PSNR(ours, reference.render(float(x), float(y), float(yaw), (t_ns - truth.spec.t0_ns) * 1e-9)))
    # Measured 23-26 dB (a 320 px source upsampled); half a degree of pitch error gives ~19 dB.
    assert np.median(psnr) > 22.0 and min(psnr) > 20.0, psnr


def test_pose_gap_limit_follows_the_source_period():
    cfg = TimelineConfig()
    assert odom_gap_limit_ns(np.arange(0, 10**10, 500_000_000), cfg) == 750_000_000  # 2 Hz
    assert odom_gap_limit_ns(np.arange(0, 10**9, 10_000_000), cfg) == cfg.max_odom_gap_ns  # 100 Hz: as before
    assert odom_gap_limit_ns(np.arange(0, 10**9, 100_000_000), cfg) == cfg.max_odom_gap_ns  # 10 Hz: as before


def test_a_missing_pose_splits_and_a_missing_jpeg_costs_its_frame(release: Path, clean: dict, tmp_path: Path):
    root = _copy(release, tmp_path)
    frames = _frames(root)
    del frames[12]["ego2global_rotation"]
    (root / REL).write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    (root / BLOBS / frames[28]["cams"]["CAM_F0"]["data_path"]).unlink()
    result = ingest_log(_ref(root), REGISTRY.datasets, REGISTRY.embodiments)
    reasons = _reasons(result)
    # One missing 2 Hz pose is a 1 s gap (> 1.5 periods): the episode splits there.
    assert reasons.count("undecodable_message") == 2 and "odom_gap" in reasons and "camera_gap" in reasons
    details = " ".join(q["detail"] for q in result.quarantine.to_pylist())
    assert "frame 12: missing key(s) ['ego2global_rotation']" in details and "cannot be read" in details
    kept = sum(t.num_rows for t in result.timelines.values())
    full = clean["episodes"][0][1].num_rows
    assert len(result.timelines) == 3 and kept >= full - 60, "only the ticks around the holes are lost"


def test_bad_pickles_are_quarantined_with_their_reason(release: Path, tmp_path: Path):
    data = (release / REL).read_bytes()
    frames = _frames(release)
    cases = {
        "truncated": (data[: len(data) // 2], "unreadable"),
        "not_a_list": (pickle.dumps({"frames": frames}), "wrong_schema"),
        "empty": (pickle.dumps([]), "wrong_schema"),
        "not_dicts": (pickle.dumps([[1, 2]] * 3), "wrong_schema"),
        "no_pose_keys": (
            pickle.dumps([{k: v for k, v in f.items() if k != "ego2global_translation"} for f in frames]),
            "wrong_schema",
        ),
        "no_cams": (pickle.dumps([{k: v for k, v in f.items() if k != "cams"} for f in frames]), "wrong_schema"),
        "garbage": (b"\x00not a pickle at all", "unreadable"),
    }
    for name, (payload, reason) in cases.items():
        rel = f"navsim/navsim_logs/{name}/{LOG}.pkl"
        (tmp_path / rel).parent.mkdir(parents=True)
        (tmp_path / rel).write_bytes(payload)
        result = ingest_log(_ref(tmp_path, rel), REGISTRY.datasets, REGISTRY.embodiments)
        assert _reasons(result) == [reason], (name, result.quarantine.to_pylist())
        assert result.episodes.num_rows == 0


def test_nan_poses_and_a_corrupt_jpeg_cost_only_themselves(release: Path, clean: dict, tmp_path: Path):
    root = _copy(release, tmp_path)
    frames = _frames(root)
    frames[25]["ego2global_translation"] = np.array([np.nan, np.nan, 0.0])
    (root / REL).write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    result = ingest_log(_ref(root), REGISTRY.datasets, REGISTRY.embodiments)
    assert "nan_pose" in _reasons(result) and len(result.timelines) == 2
    # A JPEG of garbage: ingest reads no pixels; the video stage loses that frame's ticks only.
    root2 = _copy(release, tmp_path / "b")
    bad = frames[10]["cams"]["CAM_F0"]["data_path"]
    (root2 / BLOBS / bad).write_bytes(b"\xff\xd8 not a jpeg")
    ((ep_id, timeline),) = clean["episodes"]
    video = undistort_log(root2 / REL, NAVSIM, clean["episodes"], None, None, tmp_path / "v", source=REL)
    assert [p.reason for p in video.problems] == ["corrupt_frame"]
    rows = pq.read_table(video.paths[ep_id]).num_rows
    lost = int((timeline["frame_index"].to_numpy() == 10).sum())
    assert rows == timeline.num_rows - lost and lost == 10


def test_a_bad_release_calibration_is_bad_calibration(release: Path, clean: dict, tmp_path: Path):
    root = _copy(release, tmp_path)
    frames = _frames(root)
    for f in frames:
        f["cams"]["CAM_F0"]["distortion"] = np.zeros(3)
    (root / REL).write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    video = undistort_log(root / REL, NAVSIM, clean["episodes"], None, None, tmp_path / "v", source=REL)
    assert [p.reason for p in video.problems] == ["bad_calibration"]
    assert "expected 5 numbers, got 3" in video.problems[0].detail
    with open_log(root / REL, REL, NAVSIM) as log:
        records = list(log.read({"image": "CAM_F0"}, want_image=lambda i: False))
    assert all(isinstance(r, ImageMsg) and r.data is None for _, r in records)
    assert not any(isinstance(r, BadMsg) for _, r in records)


def test_regeneration_is_byte_identical(release: Path, tmp_path: Path):
    generate(SampleDataConfig(out=tmp_path, **CFG), progress=False)

    def digests(root: Path) -> dict[str, str]:
        return {
            p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((root / "navsim").rglob("*"))
            if p.is_file()
        }

    assert digests(tmp_path) == digests(release) and len(digests(release)) == 41


def _navsim(release: Path) -> dict:
    """Spec overrides: the sample under ``release`` with the source block the README gives for
    NAVSIM, every episode in train."""
    navsim = source("navsim", release, glob="navsim/navsim_logs/*/*.pkl", robot_instance=ROBOT)
    return {"name": "navsim", "sources": [navsim], "params": ALL_TRAIN}


def test_the_fingerprint_covers_the_cam_f0_jpegs(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path / "data")
    (ref,) = resolve_sources(load_spec(write_spec(tmp_path, **_navsim(root))))
    assert ref.path == root / REL and ref.companions == (root / BLOBS / LOG / "CAM_F0",)
    before = source_fingerprint(ref, REGISTRY)
    jpeg = sorted((root / BLOBS / LOG / "CAM_F0").glob("*.jpg"))[5]
    jpeg.write_bytes(jpeg.read_bytes()[:-10] + b"0123456789")
    assert source_fingerprint(ref, REGISTRY) != before


@pytest.mark.slow  # tests/dags/test_mixture.py builds a NAVSIM log with every other dataset in the default suite
def test_a_navsim_log_builds_to_shards(release: Path, tiny_build):
    _, out, report = tiny_build(workers=1, **_navsim(release))
    assert not report.failed, report.failed
    assert validate_build(out) == []
    quarantine = pq.read_table(out / "quarantine.parquet").to_pylist()
    assert [q for q in quarantine if q["reason"] != "missing_frame"] == []
    assert list((out / "wds/train").glob("shard-*.tar"))
    (episode,) = pq.read_table(out / "episodes.parquet").to_pylist()
    samples = pq.read_table(
        out / f"samples/{episode['episode_id']}.parquet", columns=["context_stride", "context_distinct_frames"]
    ).to_pylist()
    # 2 Hz frames: a context stride of 10 ticks makes all 11 context frames distinct.
    assert samples and all(s["context_stride"] == 10 and s["context_distinct_frames"] == 11 for s in samples)
