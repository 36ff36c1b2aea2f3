"""The EgoWalk release layout end to end: the generated sample reads the same with the official
devkit (egowalk_dataset) and with our reader, ingests against ground truth (lost tracking and a
tracking restart each split it, by name), its frames go through the video stage with the
release's own camera, every bad case has its quarantine reason, and regeneration is bit-exact."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.logs.errors import LogBroken
from fleetdata.pipeline.logs.messages import ImageMsg, PoseMsg
from fleetdata.pipeline.logs.releases import release_companions
from fleetdata.pipeline.logs.releases.egowalk import READER, restart_rows
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.pipeline.sample_data.releases import egowalk as sample
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH, QUARANTINE_REASONS

REGISTRY = packaged_registry()
EGOWALK = REGISTRY.datasets["egowalk"]
PATHS = sample.layout_paths()
CONFIG = dict(seed=3, minutes=0.34, width=320, height=200, datasets=("egowalk",))


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("egowalk")
    generate(SampleDataConfig(out=out, **CONFIG), progress=False)
    return out


def _ref(root: Path) -> SourceRef:
    path = root / PATHS["table"]
    return SourceRef(path, PATHS["table"], "egowalk", sample.ROBOT, None, release_companions("egowalk", path))


def _ingest(root: Path):
    result = ingest_log(_ref(root), REGISTRY.datasets, REGISTRY.embodiments)
    return result, {q["reason"] for q in result.quarantine.to_pylist()}


def _copy(release: Path, tmp_path: Path) -> Path:
    shutil.copytree(release / sample.FOLDER, tmp_path / sample.FOLDER)
    return tmp_path


def _decode(data: bytes) -> np.ndarray:
    codec = av.CodecContext.create("h264", "r")
    (frame,) = [*codec.decode(av.Packet(data)), *codec.decode(None)]  # one intra access unit, then flush
    return frame.to_ndarray(format="rgb24")


def test_the_devkit_and_our_reader_read_the_same(release: Path):
    trajectory = pytest.importorskip("egowalk_dataset.datasets.trajectory.trajectory")
    traj = trajectory.EgoWalkTrajectory.from_dataset(sample.NAME, data_path=release / sample.FOLDER)
    bev = traj.odometry.get_bev(filter_valid=False)
    with READER(release / PATHS["table"], PATHS["table"], EGOWALK) as log:
        records = list(log.read({"image": "video", "odom": "odometry"}))
        cal = log.release_calibration()
    poses = [r for role, r in records if role == "odom"]
    frames = [r for role, r in records if role == "image"]
    assert len(frames) == len(traj.rgb) == len(bev) >= 150
    stamps_ns = np.array(traj.odometry.all_timestamps, np.int64) * 1_000_000
    assert [f.header_ns for f in frames] == stamps_ns.tolist()  # frame k <-> row k, as the devkit maps them
    # Poses: the devkit's (x, y, yaw) on every row we yield as a pose; the NaN rows are NaN in both.
    got = {p.header_ns: p for p in poses if isinstance(p, PoseMsg)}
    assert len(got) == len(bev) - 1  # the restart row is withheld
    for k, t in enumerate(stamps_ns.tolist()):
        if t in got:
            ours = np.array([got[t].x_m, got[t].y_m, got[t].yaw_rad])
            assert np.array_equal(np.isnan(ours), np.isnan(bev[k])) and np.allclose(ours, bev[k], equal_nan=True)
    # Frames: our Annex B access units decode to the devkit's pixels.
    for k in (0, 57, len(frames) - 1):
        assert np.array_equal(_decode(frames[k].data), traj.rgb[k])
    assert cal["camera"]["model"] == "pinhole_rational" and cal["mount"]["z_m"] == traj.camera_height


def test_ingest_matches_the_truth_in_each_tracking_frame(release: Path):
    result, reasons = _ingest(release)
    # Lost tracking: nan_pose + odom_gap; the restart: tracking_restart (+ the teleport its jump is here).
    assert reasons == {"nan_pose", "odom_gap", "tracking_restart", "teleport"}
    assert "tracking_restart" in QUARANTINE_REASONS
    episodes = result.episodes.to_pylist()
    assert len(episodes) == 3 and all(e["camera_rate_hz"] == 5.0 for e in episodes)
    truth = load_true_poses(release / f"truth/{sample.NAME}.poses.parquet")
    rows_ns = pq.read_table(release / PATHS["table"], columns=["timestamp"]).column(0).to_numpy() * 1_000_000
    restart_ns = rows_ns[sample.RESTART_ROW]
    lost_ns = rows_ns[list(sample.LOST_ROWS)]
    for e in episodes:
        tl = result.timelines[e["episode_id"]]
        t = tl["t_ns"].to_numpy()
        assert not ((t >= lost_ns.min()) & (t <= lost_ns.max())).any() and not (t == restart_ns).any()
        x, y, yaw = truth.at(t)
        fx, fy, fyaw = truth.at(np.full(len(t), restart_ns if t[0] > restart_ns else truth.t0_ns))
        ex, ey, eyaw = sample.in_frame(x, y, yaw, np.stack([fx, fy, fyaw], axis=1))
        err_m = np.hypot(tl["x_m"].to_numpy() - ex, tl["y_m"].to_numpy() - ey)
        err_deg = np.degrees(np.abs(np.angle(np.exp(1j * (tl["yaw_rad"].to_numpy() - eyaw)))))
        # Exact at the 5 Hz rows (every 4th tick: offset 0); between them the chord of the true arc.
        at_rows = tl["frame_offset_ns"].to_numpy() == 0
        assert at_rows.sum() >= len(t) // 4
        assert err_m[at_rows].max() < 1e-3 and err_deg[at_rows].max() < 0.01
        assert err_m.max() < 0.03


def test_frames_go_through_the_video_stage_with_the_release_camera(release: Path, tmp_path: Path):
    ref = _ref(release)
    episodes = sorted(ingest_log(ref, REGISTRY.datasets, REGISTRY.embodiments).timelines.items())
    result = undistort_log(ref.path, EGOWALK, episodes, None, None, tmp_path, source=ref.source)
    assert result.problems == []
    for ep_id, timeline in episodes:
        rows = pq.read_table(result.paths[ep_id]).to_pylist()
        assert len(rows) == timeline.num_rows  # every tick has its frame (the nearest 5 Hz one)
    import cv2

    img = cv2.imdecode(np.frombuffer(rows[len(rows) // 2]["jpeg"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (IMAGE_HEIGHT, IMAGE_WIDTH, 3) and 30 < img.mean() < 225


def test_a_missing_video_quarantines_the_log(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    (root / PATHS["video"]).unlink()
    result, reasons = _ingest(root)
    assert reasons == {"unreadable"} and result.episodes.num_rows == 0
    assert "missing" in result.quarantine.to_pylist()[0]["detail"]


def test_a_truncated_video_keeps_the_frames_before_the_cut(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    video = root / PATHS["video"]
    video.write_bytes(video.read_bytes()[: int(video.stat().st_size * 0.6)])
    records = []
    with READER(root / PATHS["table"], PATHS["table"], EGOWALK) as log, pytest.raises(LogBroken, match="breaks off"):
        records.extend(log.read({"image": "video", "odom": "odometry"}))
    frames = [r for role, r in records if role == "image"]
    assert 60 < len(frames) < 100 and all(isinstance(f, ImageMsg) for f in frames)
    assert sum(role == "odom" for role, _ in records) == len(pq.read_table(root / PATHS["table"]))  # all rows
    result, reasons = _ingest(root)
    assert {"nan_pose", "tracking_restart", "unreadable"} <= reasons
    last_ns = frames[-1].header_ns
    assert result.episodes.num_rows >= 1
    for tl in result.timelines.values():
        assert (tl["t_ns"].to_numpy() <= last_ns + 100_000_000).all()  # no tick without a frame near it


def test_a_table_missing_a_column_is_wrong_schema(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    table = pq.read_table(root / PATHS["table"])
    pq.write_table(table.drop_columns(["quat_w"]), root / PATHS["table"])
    result, reasons = _ingest(root)
    assert reasons == {"wrong_schema"} and "quat_w" in result.quarantine.to_pylist()[0]["detail"]


def test_a_restart_after_nan_rows_splits_by_name(release: Path, tmp_path: Path):
    # As when the 5 Hz row falls on the grab where the tracker was off: NaN, then the new origin.
    root = _copy(release, tmp_path)
    df = pq.read_table(root / PATHS["table"]).to_pandas()
    df.loc[sample.RESTART_ROW - 1, [c for c in df.columns if c.startswith(("cart_", "quat_"))]] = np.nan
    pq.write_table(pq.read_table(root / PATHS["table"]).from_pandas(df), root / PATHS["table"])
    result, reasons = _ingest(root)
    assert {"tracking_restart", "nan_pose", "odom_gap"} <= reasons and result.episodes.num_rows == 3


def test_restart_rows_catches_a_jump_too_slow_for_a_teleport():
    t = np.arange(6, dtype=np.int64) * 200_000_000
    xyz = np.zeros((6, 3))
    xyz[:, 0] = [0.0, 0.3, 0.6, 0.85, 0.05, 0.35]  # back at the origin after 0.85 m: 4 m/s < teleport's 4.75
    assert restart_rows(t, xyz, np.ones(6, bool)).tolist() == [4]
    xyz[:, 0] = [-0.6, -0.3, 0.0, 0.3, 0.6, 0.9]  # walking through the origin is no restart
    assert restart_rows(t, xyz, np.ones(6, bool)).tolist() == []
    finite = np.array([True, True, False, False, True, True])  # long outage: walking could cover it
    xyz[:, 0] = [3.0, 3.3, np.nan, np.nan, 0.1, 0.4]
    assert restart_rows(t, xyz, finite).tolist() == [4]


def test_a_missing_camera_is_missing_calibration(release: Path, tmp_path: Path):
    root = _copy(release, tmp_path)
    (root / PATHS["camera"]).write_text(json.dumps({}))
    ref = _ref(root)
    episodes = sorted(ingest_log(ref, REGISTRY.datasets, REGISTRY.embodiments).timelines.items())
    result = undistort_log(ref.path, EGOWALK, episodes, None, None, tmp_path / "v", source=ref.source)
    assert {p.reason for p in result.problems} == {"missing_calibration"}


def _digests(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "manifest.json"
    }


def test_regeneration_is_byte_identical(release: Path, tmp_path: Path):
    generate(SampleDataConfig(out=tmp_path, **CONFIG), progress=False)
    assert _digests(tmp_path) == _digests(release)
    assert set(_digests(release)) >= set(PATHS.values())
