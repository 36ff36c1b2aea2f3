"""The GNM processed layout end to end: a generated GNM folder ingests against ground truth, its
numbered JPEGs go through the video stage with the assumed pinhole, and it builds to shards."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.dags.manifest import validate_build
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH
from tests.builds import ALL_TRAIN, source

REGISTRY = packaged_registry()
GNM = REGISTRY.datasets["gnm_processed"]
TRAJ = "gnm/jackal_traj_000"


@pytest.fixture(scope="module")
def gnm_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gnm")
    generate(SampleDataConfig(out=out, seed=4, minutes=0.34, width=320, height=180, datasets=("gnm",)), progress=False)
    return out


def _ref(root: Path) -> SourceRef:
    return SourceRef(root / TRAJ, TRAJ, "gnm_processed", "gnm-01", None)


def test_the_generator_writes_the_gnm_layout(gnm_dir: Path):
    manifest = json.loads((gnm_dir / "manifest.json").read_text())
    assert [log["dataset"] for log in manifest["logs"]] == ["gnm_processed"]
    folder = gnm_dir / TRAJ
    data = pickle.loads((folder / "traj_data.pkl").read_bytes())
    n = len(data["yaw"])
    assert data["position"].shape == (n, 2) and n == len(list(folder.glob("*.jpg"))) >= 80
    assert cv2.imread(str(folder / "0.jpg")) is not None
    assert np.abs(data["yaw"]).max() <= np.pi


def test_gnm_ingest_matches_ground_truth(gnm_dir: Path):
    result = ingest_log(_ref(gnm_dir), REGISTRY.datasets, REGISTRY.embodiments)
    assert result.quarantine.num_rows == 0
    (row,) = result.episodes.to_pylist()
    assert row["stamp_source"] == "receive" and row["dataset_id"] == GNM.id and row["camera_rate_hz"] == 4.0
    tl = result.timelines[row["episode_id"]]
    truth = load_true_poses(gnm_dir / "truth/jackal_traj_000.poses.parquet")
    t = tl["t_ns"].to_numpy()
    x, y, yaw = truth.at(t)
    at_frames = tl["frame_offset_ns"].to_numpy() == 0  # every 5th tick is a frame (pose sample) time
    assert at_frames.sum() >= 70
    # Exact at the recorded poses; between them a 4 Hz chord of the true arc.
    assert np.abs(tl["x_m"].to_numpy() - x)[at_frames].max() < 1e-9
    assert np.abs(tl["y_m"].to_numpy() - y)[at_frames].max() < 1e-9
    assert np.hypot(tl["x_m"].to_numpy() - x, tl["y_m"].to_numpy() - y).max() < 0.02
    d = np.angle(np.exp(1j * (tl["yaw_rad"].to_numpy() - yaw)))
    assert np.abs(d)[at_frames].max() < 1e-9
    # Each tick points at the nearest image: image i is at i / 4 Hz.
    fi = tl["frame_index"].to_numpy().astype(np.int64)
    assert np.array_equal(fi * 250_000_000 - t, tl["frame_offset_ns"].to_numpy())
    # Velocities come from the poses (the layout has none): forward speed matches the truth's.
    v_true = np.interp(t, truth.t_ns, truth.v_mps)
    assert np.abs(tl["v_mps"].to_numpy() - v_true).max() < 0.15


def test_gnm_frames_go_through_the_video_stage(gnm_dir: Path, tmp_path: Path):
    ref = _ref(gnm_dir)
    episodes = sorted(ingest_log(ref, REGISTRY.datasets, REGISTRY.embodiments).timelines.items())
    result = undistort_log(ref.path, GNM, episodes, None, None, tmp_path, source=ref.source)
    assert result.problems == []
    ((ep_id, timeline),) = episodes
    rows = pq.read_table(result.paths[ep_id]).to_pylist()
    assert len(rows) == timeline.num_rows  # every tick has its frame
    img = cv2.imdecode(np.frombuffer(rows[len(rows) // 2]["jpeg"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (IMAGE_HEIGHT, IMAGE_WIDTH, 3)
    # The view's centre column looks where the source image's centre column does (level, ahead).
    src = cv2.imread(str(gnm_dir / TRAJ / f"{timeline['frame_index'][len(rows) // 2].as_py()}.jpg"))
    assert 40 < img.mean() < 220 and abs(float(img[:, :, 0].mean()) - float(src[:, :, 0].mean())) < 40


def test_a_gnm_folder_builds_to_shards(gnm_dir: Path, tiny_build):
    gnm = source("gnm_processed", gnm_dir, glob="gnm/*", robot_instance="gnm-01")
    _, out, report = tiny_build("gnm", sources=[gnm], params=ALL_TRAIN, workers=1)
    assert not report.failed, report.failed
    assert validate_build(out) == []
    quarantine = pq.read_table(out / "quarantine.parquet").to_pylist()
    assert [q for q in quarantine if q["reason"] != "missing_frame"] == []
    assert list((out / "wds/train").glob("shard-*.tar")) and list((out / "parquet/train").glob("part-*.parquet"))
    # 4 Hz images: the dataset's context stride of 5 ticks makes all 11 context frames distinct.
    (episode,) = pq.read_table(out / "episodes.parquet").to_pylist()
    samples = pq.read_table(
        out / f"samples/{episode['episode_id']}.parquet", columns=["context_stride", "context_distinct_frames"]
    ).to_pylist()
    assert samples and all(s["context_stride"] == 5 and s["context_distinct_frames"] == 11 for s in samples)


def test_a_missing_image_is_a_gap_not_the_end(gnm_dir: Path, tmp_path: Path):
    import shutil

    folder = tmp_path / "gnm/jackal_traj_000"
    shutil.copytree(gnm_dir / TRAJ, folder)
    (folder / "40.jpg").unlink()
    result = ingest_log(
        SourceRef(folder, TRAJ, "gnm_processed", "gnm-01", None), REGISTRY.datasets, REGISTRY.embodiments
    )
    reasons = [r["reason"] for r in result.quarantine.to_pylist()]
    assert "undecodable_message" in reasons and "camera_gap" in reasons
    kept = sum(t.num_rows for t in result.timelines.values())
    full = sum(
        t.num_rows for t in ingest_log(_ref(gnm_dir), REGISTRY.datasets, REGISTRY.embodiments).timelines.values()
    )
    assert kept >= full - 20, "only the ticks around the missing image are lost"
