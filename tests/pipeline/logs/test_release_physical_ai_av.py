"""PhysicalAI-AV: the f-theta camera model, the clip reader and the sample release, against the
generator's truth and NVIDIA's own devkit (``physical_ai_av``, when installed)."""

from __future__ import annotations

import math
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.bench.video import fractal_noise, oracle_maps, oracle_view
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.logs.releases.physical_ai_av import (
    CAMERA,
    READER,
    companions,
    layout_paths,
    mount_from_extrinsics,
)
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.pipeline.sample_data.releases.physical_ai_av import ROBOT, lens
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.pipeline.video.calibration import CalibrationError
from fleetdata.pipeline.video.camera import CameraMount, FTheta, camera_from_dict
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.pipeline.video.undistort import build_plan
from fleetdata.pipeline.video.view import TargetView, default_view
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef

REGISTRY = packaged_registry()
PAI = REGISTRY.datasets["physical_ai_av"]
FRONT_WIDE = lens(1920, 1080, np.random.default_rng(3))
MOUNT = CameraMount(1.7, 0.0, 1.45, 0.0, 0.03, 0.0)


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pai")
    generate(SampleDataConfig(out=out, seed=5, minutes=0.34, width=320, datasets=("physical_ai_av",)), progress=False)
    return out


def _clip(root: Path) -> Path:
    (mp4,) = sorted((root / "physical_ai_av/camera").glob(f"*/*/*.{CAMERA}.mp4"))
    return mp4


def _ref(root: Path, mp4: Path | None = None) -> SourceRef:
    mp4 = mp4 or _clip(root)
    rel = mp4.relative_to(root).as_posix()
    return SourceRef(mp4, rel, "physical_ai_av", ROBOT, None, companions(mp4))


def _copy(release: Path, tmp_path: Path) -> Path:
    shutil.copytree(release / "physical_ai_av", tmp_path / "physical_ai_av")
    return tmp_path


def _truth(release: Path):
    (poses,) = sorted((release / "truth").glob("*.poses.parquet"))
    return load_true_poses(poses)


# --- the f-theta model ------------------------------------------------------------------------


def test_ftheta_pixel_ray_pixel_round_trip():
    u, v = np.meshgrid(np.linspace(-0.5 + 1e-6, 1919.5 - 1e-6, 241), np.linspace(-0.5 + 1e-6, 1079.5 - 1e-6, 137))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    rays, valid = FRONT_WIDE.unproject(uv)
    assert valid.all() and np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    back, valid_back = FRONT_WIDE.project(rays * 7.5)
    assert valid_back.all()
    assert np.abs(back - uv).max() < 1e-6
    # The forward polynomial in pixels: the middle row's edge is fw(theta) pixels from (cx, cy).
    theta = np.arccos(rays[:, 2])
    r = np.hypot(uv[:, 0] - FRONT_WIDE.cx, uv[:, 1] - FRONT_WIDE.cy)
    assert np.abs(np.polynomial.polynomial.polyval(theta, FRONT_WIDE.fw_poly) - r).max() < 1e-6
    # Outside the image, behind the lens beyond the valid angle: invalid.
    assert not FRONT_WIDE.unproject(np.array([[-3.0, 500.0]]))[1][0]
    assert not FRONT_WIDE.project(np.array([[0.0, 0.0, -1.0]]))[1][0]


def test_ftheta_dict_scaled_and_view():
    assert camera_from_dict(FRONT_WIDE.to_dict()) == FRONT_WIDE
    small = FRONT_WIDE.scaled(1 / 6)
    assert (small.width, small.height) == (320, 180)
    ray = np.array([[0.3, -0.1, 1.0]])
    uv_big, _ = FRONT_WIDE.project(ray)
    uv_small, _ = small.project(ray)
    assert np.abs((uv_big + 0.5) / 6 - 0.5 - uv_small).max() < 1e-9
    assert default_view(FRONT_WIDE).hfov_deg == 120.0  # wider than 120: capped
    with pytest.raises(ValueError):
        FTheta(100, 100, 50.0, 50.0, (0.0, 100.0, 0.0, -60.0), (0.0, 0.01), max_angle_rad=1.2)  # fw turns at 0.75


def test_ftheta_view_matches_the_supersampled_oracle():
    image = fractal_noise(FRONT_WIDE.width, FRONT_WIDE.height, seed=11)
    psnr = {}
    camera = REGISTRY.datasets["physical_ai_av"].camera
    assert camera.view_hfov_deg == 110.0  # the dataset's own view
    for hfov_deg in (110.0, 120.0):
        view = TargetView(hfov_deg, pitch_down_deg=camera.view_pitch_down_deg)
        oracle = oracle_view(image, oracle_maps(FRONT_WIDE, MOUNT, view), view, 0)
        plan = build_plan(FRONT_WIDE, MOUNT, view, (FRONT_WIDE.width, FRONT_WIDE.height), "gray")
        psnr[hfov_deg] = cv2.PSNR(plan.apply_gray(image)[..., 0], oracle)
    # 40.5 dB at the dataset's 110 degrees; at the lens's full 120 (the pinhole's stretched edges) 39.8 dB.
    assert psnr[110.0] >= 40.0 and psnr[120.0] >= 39.5, psnr


def test_ftheta_agrees_with_the_devkit_model():
    cm = pytest.importorskip("physical_ai_av.utils.camera_models")
    pd = pytest.importorskip("pandas")
    row = {"width": 1920, "height": 1080, "cx": FRONT_WIDE.cx, "cy": FRONT_WIDE.cy}
    row |= {f"fw_poly_{i}": c for i, c in enumerate(FRONT_WIDE.fw_poly)}
    row |= {f"bw_poly_{i}": c for i, c in enumerate(FRONT_WIDE.bw_poly)}
    devkit = cm.FThetaCameraModel.from_camera_row(pd.Series(row))
    rays = np.array([[0.2, 0.1, 1.0], [-0.9, 0.3, 0.5], [0.01, -0.4, 1.0]])
    uv, _ = FRONT_WIDE.project(rays)
    assert np.abs(devkit.ray2pixel(rays) - uv).max() < 1e-9  # the same forward model
    ours, _ = FRONT_WIDE.unproject(uv)
    # The devkit's pixel2ray uses the fitted backward polynomial: equal to that fit's accuracy.
    assert np.degrees(np.arccos(np.clip((devkit.pixel2ray(uv) * ours).sum(axis=1), -1, 1))).max() < 0.1


# --- the reader on the sample release ---------------------------------------------------------


def test_ingest_poses_match_the_truth(release: Path):
    result = ingest_log(_ref(release), REGISTRY.datasets, REGISTRY.embodiments)
    assert result.quarantine.num_rows == 0
    (row,) = result.episodes.to_pylist()
    assert row["dataset_id"] == PAI.id and row["camera_rate_hz"] == pytest.approx(30.0, abs=0.1)
    tl = result.timelines[row["episode_id"]]
    assert tl.num_rows >= 380
    truth = _truth(release)
    t = tl["t_ns"].to_numpy()
    x, y, yaw = truth.at(t)
    # 100 Hz egomotion, linearly interpolated to the ticks: a chord of the true arc, < 1 mm at 10 m/s.
    assert np.hypot(tl["x_m"].to_numpy() - x, tl["y_m"].to_numpy() - y).max() < 1e-3
    assert np.degrees(np.abs(np.angle(np.exp(1j * (tl["yaw_rad"].to_numpy() - yaw))))).max() < 0.01
    assert np.abs(tl["v_mps"].to_numpy() - np.interp(t, truth.t_ns, truth.v_mps)).max() < 0.2
    assert np.nanmax(tl["v_mps"].to_numpy()) > 5.0  # a car, not a robot


def test_release_calibration_is_the_true_camera_and_mount(release: Path):
    import json

    true = json.loads((release / f"calibration/{ROBOT}.json").read_text())
    with READER(_clip(release), "pai", PAI) as log:
        doc = log.release_calibration()
    camera, mount = camera_from_dict(doc["camera"]), CameraMount.from_dict(doc["mount"])
    assert camera == camera_from_dict(true["camera"])
    # A point 20 m ahead, 2 m left, on the ground, projects to the same pixel with both mounts
    # (the extrinsics' translation is float32 in the release: ~1e-7 m).
    ground = np.array([20.0, 2.0, 0.0, 1.0])
    pixels = []
    for m in (mount, CameraMount.from_dict(true["mount"])):
        p_opt = np.linalg.inv(m.T_base_optical()) @ ground
        pixels.append(camera.project(p_opt[None, :3])[0][0])
    assert np.abs(pixels[0] - pixels[1]).max() < 1e-3
    # The camera looks ahead: the forward axis lands near the principal point.
    ahead = np.linalg.inv(mount.T_base_optical()) @ np.array([100.0, 0.0, 1.45, 1.0])
    uv = camera.project(ahead[None, :3])[0][0]
    assert abs(uv[0] - camera.cx) < 10 and abs(uv[1] - camera.cy) < 10


def test_mount_from_extrinsics_inverts_the_mount():
    from scipy.spatial.transform import Rotation

    m = CameraMount(1.2, -0.3, 1.5, 0.05, 0.12, -0.4)
    T = m.T_base_optical()
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    back = mount_from_extrinsics(*q, *T[:3, 3])
    assert np.allclose(back.T_base_optical(), T, atol=1e-12)


def test_frames_go_through_the_video_stage(release: Path, tmp_path: Path):
    ref = _ref(release)
    episodes = sorted(ingest_log(ref, REGISTRY.datasets, REGISTRY.embodiments).timelines.items())
    result = undistort_log(ref.path, PAI, episodes, None, None, tmp_path, source=ref.source)
    assert result.problems == []
    ((ep_id, timeline),) = episodes
    rows = pq.read_table(result.paths[ep_id]).to_pylist()
    assert len(rows) == timeline.num_rows
    # Every frame of the 30 fps video is used by some tick at 20 Hz (2 ticks per 3 frames).
    fi = timeline["frame_index"].to_numpy()
    assert len(np.unique(fi)) >= 0.6 * len(fi)
    # The view looks like the scene: the upper rows are sky (blue, bright), the lower road.
    img = cv2.imdecode(np.frombuffer(rows[len(rows) // 2]["jpeg"], np.uint8), cv2.IMREAD_COLOR)
    top, bottom = img[:20].astype(float).mean(axis=(0, 1)), img[-20:].astype(float).mean(axis=(0, 1))
    assert top[0] > top[2] and top.mean() > bottom.mean()


def test_bframe_stamps_follow_presentation_order(release: Path):
    with READER(_clip(release), "pai", PAI) as log:
        frames = [r for role, r in log.read({"image": CAMERA}) if role == "image"]
    stamps_us = pq.read_table(layout_paths(_clip(release))["frame_timestamps"]).column("timestamp").to_numpy()
    header = np.array([f.header_ns for f in frames])
    assert len(frames) == len(stamps_us)
    assert (np.diff(header) < 0).any()  # decode order differs from presentation order (B-frames)
    assert np.array_equal(np.sort(header), stamps_us * 1000)
    recv = np.array([f.recv_ns for f in frames])
    assert (np.diff(recv) >= 0).all() and (recv >= header).all()


def test_regeneration_is_byte_identical(release: Path, tmp_path: Path):
    generate(
        SampleDataConfig(out=tmp_path, seed=5, minutes=0.34, width=320, datasets=("physical_ai_av",)), progress=False
    )
    for path in sorted((release / "physical_ai_av").rglob("*")):
        if path.is_file():
            assert (tmp_path / path.relative_to(release)).read_bytes() == path.read_bytes(), path.name


# --- bad cases --------------------------------------------------------------------------------


def _reasons(root: Path, mp4: Path | None = None) -> list[str]:
    return [
        r["reason"] for r in ingest_log(_ref(root, mp4), REGISTRY.datasets, REGISTRY.embodiments).quarantine.to_pylist()
    ]


def test_missing_mp4(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    _clip(root).unlink()
    mp4 = root / _clip(release).relative_to(release)
    assert _reasons(root, mp4) == ["unreadable_file"]  # ingest's own check of the log path
    from fleetdata.pipeline.logs.errors import LogError

    with pytest.raises(LogError) as exc:
        READER(mp4, "pai", PAI)
    assert exc.value.reason == "unreadable"


def test_truncated_mp4_keeps_the_frames_before(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    mp4 = _clip(root)
    data = mp4.read_bytes()
    mp4.write_bytes(data[: len(data) // 2])
    result = ingest_log(_ref(root), REGISTRY.datasets, REGISTRY.embodiments)
    reasons = [r["reason"] for r in result.quarantine.to_pylist()]
    assert "unreadable" in reasons, reasons
    kept = sum(t.num_rows for t in result.timelines.values())
    assert 100 < kept < 300, kept  # about the first half of the clip


def test_egomotion_without_a_column(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    ego = layout_paths(_clip(root))["egomotion"]
    pq.write_table(pq.read_table(ego).drop_columns(["qw"]), ego)
    assert _reasons(root) == ["wrong_schema"]


def test_timestamps_shorter_than_the_video(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    stamps = layout_paths(_clip(root))["frame_timestamps"]
    table = pq.read_table(stamps)
    pq.write_table(table.slice(0, table.num_rows - 60), stamps)  # the last 2 s of frames unstamped
    result = ingest_log(_ref(root), REGISTRY.datasets, REGISTRY.embodiments)
    reasons = [r["reason"] for r in result.quarantine.to_pylist()]
    assert "undecodable_message" in reasons
    kept = sum(t.num_rows for t in result.timelines.values())
    assert kept >= 300  # the stamped frames are kept


def test_timestamps_out_of_order(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    stamps = layout_paths(_clip(root))["frame_timestamps"]
    t = pq.read_table(stamps).column("timestamp").to_numpy().copy()
    t[10], t[11] = t[11], t[10]
    pq.write_table(pa.table({"timestamp": t}), stamps)
    assert "stamp_order" in _reasons(root)


@pytest.mark.parametrize("damage", ["non_monotonic", "missing_row"])
def test_bad_calibration(release: Path, tmp_path: Path, damage: str):
    root = _copy(release, tmp_path)
    intr = layout_paths(_clip(root))["camera_intrinsics"]
    table = pq.read_table(intr)
    if damage == "non_monotonic":
        f = table.column("fw_poly_1")[0].as_py()
        # r = f (t - 1.5 t^3) turns over at 27 degrees, inside the image.
        i = table.schema.get_field_index("fw_poly_3")
        table = table.set_column(i, "fw_poly_3", pa.array([-1.5 * f]))
    else:
        table = table.slice(0, 0)
    pq.write_table(table, intr)
    with READER(_clip(root), "pai", PAI) as log, pytest.raises(CalibrationError):
        log.release_calibration()
    ref = _ref(root)
    episodes = sorted(ingest_log(ref, REGISTRY.datasets, REGISTRY.embodiments).timelines.items())
    result = undistort_log(ref.path, PAI, episodes, None, None, tmp_path / "frames", source=ref.source)
    assert [p.reason for p in result.problems] == ["bad_calibration"]


# --- NVIDIA's devkit on the same files ------------------------------------------------------


def _hf_cache(release: Path, cache: Path, revision: str) -> None:
    """The release as the devkit's Hugging Face cache holds it: chunk folders zipped back."""
    root = release / "physical_ai_av"
    snap = cache / "datasets--nvidia--PhysicalAI-Autonomous-Vehicles" / "snapshots" / revision
    for path in sorted(root.rglob("*")):
        if path.is_file() and ".chunk_" not in path.parent.name:
            target = snap / path.relative_to(root)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(path, target)
    for folder in sorted(p for p in root.rglob("*.chunk_*") if p.is_dir()):
        archive = snap / folder.relative_to(root).parent / f"{folder.name}.zip"
        archive.parent.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(archive, "w") as zf:
            for member in sorted(folder.iterdir()):
                zf.write(member, member.name)


def test_the_devkit_reads_the_same_clip(release: Path, tmp_path: Path, monkeypatch):
    physical_ai_av = pytest.importorskip("physical_ai_av")
    import huggingface_hub

    # Offline, from the cache only (the flag is read once at import).
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    revision = "0" * 40
    _hf_cache(release, tmp_path / "hf", revision)
    ds = physical_ai_av.PhysicalAIAVDatasetInterface(revision=revision, cache_dir=tmp_path / "hf")
    (clip,) = ds.clip_index.index
    ego = ds.get_clip_feature(clip, "egomotion")
    video = ds.get_clip_feature(clip, CAMERA)
    intrinsics = ds.get_clip_feature(clip, "camera_intrinsics").camera_models[CAMERA]
    extrinsics = ds.get_clip_feature(clip, "sensor_extrinsics").sensor_poses[CAMERA]

    with READER(_clip(release), "pai", PAI) as log:
        records = list(log.read({"image": CAMERA, "odom": "egomotion"}))
        doc = log.release_calibration()
    poses = [r for role, r in records if role == "odom"]
    t_us = np.array([p.header_ns // 1000 for p in poses])
    devkit_pose = ego(t_us).pose
    xyz = devkit_pose.translation
    yaw = devkit_pose.rotation.as_euler("ZYX")[:, 0]
    assert np.abs(xyz[:, 0] - [p.x_m for p in poses]).max() < 1e-9
    assert np.abs(xyz[:, 1] - [p.y_m for p in poses]).max() < 1e-9
    assert np.abs(np.angle(np.exp(1j * (yaw - [p.yaw_rad for p in poses])))).max() < 1e-9

    # Frames: the devkit's picture at a frame's stamp is the picture our packet with that stamp holds.
    frames = [r for role, r in records if role == "image"]
    assert np.array_equal(np.sort([f.header_ns for f in frames]), video.timestamps * 1000)
    import av

    decoded = {}
    codec = av.CodecContext.create("h264", "r")
    for f in frames:
        for picture in codec.decode(av.Packet(f.data)):
            decoded[len(decoded)] = picture.to_ndarray(format="rgb24")
    for picture in codec.decode(None):
        decoded[len(decoded)] = picture.to_ndarray(format="rgb24")
    picks = np.array([0, 7, 100, len(video.timestamps) - 1])
    images, stamps = video.decode_images_from_timestamps(video.timestamps[picks])
    assert np.array_equal(stamps, video.timestamps[picks])
    for k, image in zip(picks, images):
        assert np.array_equal(image, decoded[int(k)])

    # Calibration: the devkit's camera and sensor pose are ours.
    camera, mount = camera_from_dict(doc["camera"]), CameraMount.from_dict(doc["mount"])
    rays = np.array([[0.2, 0.1, 1.0], [-0.7, -0.2, 0.6]])
    assert np.abs(intrinsics.ray2pixel(rays) - camera.project(rays)[0]).max() < 1e-9
    assert np.allclose(extrinsics.as_matrix(), mount.T_base_optical(), atol=1e-6)


def test_a_path_outside_the_layout_is_unreadable(tmp_path: Path):
    stray = tmp_path / "clip.mp4"
    stray.write_bytes(b"")
    assert companions(stray) == ()
    from fleetdata.pipeline.logs.errors import LogError

    with pytest.raises(LogError) as exc:
        READER(stray, "stray", PAI)
    assert exc.value.reason == "unreadable"


def test_default_view_of_a_narrow_ftheta():
    narrow = replace(FRONT_WIDE, fw_poly=tuple(c * 3 for c in FRONT_WIDE.fw_poly), bw_poly=(0.0, 1 / (3 * 872.0)))
    hfov = default_view(narrow).hfov_deg
    assert hfov < 120.0 and hfov % 5 == 0 and math.isfinite(hfov)
