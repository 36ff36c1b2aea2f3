"""CODa's release layout end to end: generated sequences read as the coda-devkit reads them, the
reader's base poses against ground truth, the release calibration against the devkit's projection
chain, frames through the video stage against the renderer's own view, every bad case, and
byte-identical regeneration. (The devkit needs ROS and is not on PyPI: its readers are re-done
here with numpy/yaml exactly as its helpers/ files do.)"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.logs import open_log
from fleetdata.pipeline.logs.messages import BadMsg, ImageMsg, PoseMsg
from fleetdata.pipeline.logs.releases import release_companions
from fleetdata.pipeline.logs.releases.coda import mount_from_matrix
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, _posts_clear_of_path, generate, plan_logs
from fleetdata.pipeline.sample_data.logs import synthesize_log
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.scene import make_scene
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.pipeline.video.calibration import calibration_from_document
from fleetdata.pipeline.video.camera import CameraMount, PinholeRadtan, camera_from_dict
from fleetdata.pipeline.video.stage import dataset_view, undistort_log
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef

REGISTRY = packaged_registry()
CODA = REGISTRY.datasets["coda"]
CFG = dict(seed=3, minutes=0.34, width=320, height=180, datasets=("coda",))


@pytest.fixture(scope="module")
def coda_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("coda")
    generate(SampleDataConfig(out=out, **CFG), progress=False)
    return out


def _ref(root: Path, seq: str = "0") -> SourceRef:
    rel = f"coda/timestamps/{seq}.txt"
    return SourceRef(root / rel, rel, "coda", "coda-husky", None)


def _copy(coda_dir: Path, tmp_path: Path) -> Path:
    shutil.copytree(coda_dir / "coda", tmp_path / "coda")
    return tmp_path


def _ingest(root: Path, seq: str = "0"):
    return ingest_log(_ref(root, seq), REGISTRY.datasets, REGISTRY.embodiments)


def _reasons(result) -> list[str]:
    return sorted({r["reason"] for r in result.quarantine.to_pylist()})


def _extrinsic(path: Path) -> np.ndarray:
    """helpers/calibration.py: load_extrinsic_matrix, verbatim in numpy."""
    calib_ext = yaml.safe_load(path.read_text())["extrinsic_matrix"]
    if "R" in calib_ext and "T" in calib_ext:
        T = np.eye(4)
        T[:3, :3] = np.array(calib_ext["R"]["data"]).reshape(calib_ext["R"]["rows"], calib_ext["R"]["cols"])
        T[:3, 3] = np.array(calib_ext["T"])
        return T
    return np.array(calib_ext["data"]).reshape(calib_ext["rows"], calib_ext["cols"])


def test_the_layout_reads_as_the_devkit_reads_it(coda_dir: Path):
    root = coda_dir / "coda"
    for seq in ("0", "1"):
        ts = np.loadtxt(root / f"timestamps/{seq}.txt", dtype=np.float64)  # vis_annos_rgb.py
        poses = np.fromfile(root / f"poses/dense/{seq}.txt", sep=" ").reshape(-1, 8)  # vis_annos_rviz.py
        images = sorted((root / f"2d_rect/cam0/{seq}").glob("*.jpg"))
        assert len(ts) == len(poses) == len(images) >= 190
        assert np.array_equal(poses[:, 0], ts) and np.all(np.diff(ts) > 0.09)
        assert (root / f"2d_rect/cam0/{seq}/2d_rect_cam0_{seq}_{len(ts) - 1}.jpg").exists()
        assert cv2.imread(str(images[0])).shape == (171, 204, 3)
        # LeGO-LOAM's map frame is the lidar's first pose; quaternions w first, unit.
        q = poses[:, 4:8]
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-7)
        cal = root / f"calibrations/{seq}"
        assert sorted(p.name for p in cal.iterdir()) == sorted(
            f"calib_{n}.yaml"
            for n in (
                "cam0_intrinsics",
                "cam0_to_cam1",
                "cam1_intrinsics",
                "os1_to_base",
                "os1_to_cam0",
                "os1_to_cam1",
                "os1_to_vnav",
            )
        )
        for name in ("os1_to_base", "os1_to_cam0", "os1_to_cam1", "os1_to_vnav", "cam0_to_cam1"):
            T = _extrinsic(cal / f"calib_{name}.yaml")
            assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert np.abs(np.fromfile(root / "poses/dense/0.txt", sep=" ").reshape(-1, 8)[0, 1:4]).max() < 0.2
    rel = "coda/timestamps/0.txt"
    assert [c.as_posix() for c in release_companions("coda", Path(rel))] == [
        "coda/2d_rect/cam0/0",
        "coda/poses/dense_global/0.txt",
        "coda/poses/dense/0.txt",
        "coda/calibrations/0",
    ]


def test_the_release_calibration_projects_as_the_devkit_chain(coda_dir: Path):
    """Lidar points to rectified pixels with the devkit's chain (P @ R @ T_os1_to_cam0, and the
    projection_matrix of gen_calibrations.py) land where our camera + mount put them."""
    cal = coda_dir / "coda/calibrations/0"
    intr = yaml.safe_load((cal / "calib_cam0_intrinsics.yaml").read_text())
    P = np.array(intr["projection_matrix"]["data"]).reshape(3, 4)
    R = np.array(intr["rectification_matrix"]["data"]).reshape(3, 3)
    T_cam_os1 = _extrinsic(cal / "calib_os1_to_cam0.yaml")
    T_base_os1 = _extrinsic(cal / "calib_os1_to_base.yaml")
    proj = np.array(yaml.safe_load((cal / "calib_os1_to_cam0.yaml").read_text())["projection_matrix"]["data"])
    rng = np.random.default_rng(0)
    p_os1 = np.c_[rng.uniform(3, 30, 200), rng.uniform(-8, 8, 200), rng.uniform(-1.5, 2, 200), np.ones(200)]
    rect = P @ np.vstack([R @ (T_cam_os1 @ p_os1.T)[:3], np.ones(200)])
    uv_devkit = (rect[:2] / rect[2]).T
    via_proj = proj.reshape(3, 4) @ p_os1.T
    assert np.abs((via_proj[:2] / via_proj[2]).T - uv_devkit).max() < 1e-9

    with open_log(coda_dir / "coda/timestamps/0.txt", "coda/timestamps/0.txt", CODA) as log:
        calibration = calibration_from_document(log.release_calibration(), "coda")
    camera, mount = calibration.camera, calibration.mount
    assert isinstance(camera, PinholeRadtan) and (camera.width, camera.height) == (204, 171)
    p_base = (T_base_os1 @ p_os1.T).T[:, :3]
    T = mount.T_base_optical()
    uv, valid = camera.project((p_base - T[:3, 3]) @ T[:3, :3])
    inside = (uv_devkit[:, 0] > 0) & (uv_devkit[:, 0] < 203) & (uv_devkit[:, 1] > 0) & (uv_devkit[:, 1] < 170)
    assert inside.sum() > 50 and valid[inside].all()
    assert np.abs(uv - uv_devkit)[inside].max() < 1e-6
    # The camera is the generator's true one: the rectified cam0, 8.96 deg down.
    true = plan_logs(SampleDataConfig(out=coda_dir, **CFG))[0].calibration
    assert camera.to_dict() == camera_from_dict(true["camera"]).to_dict()
    assert np.allclose(list(mount.to_dict().values()), list(true["mount"].values()), atol=1e-9)
    # mount_from_matrix inverts CameraMount.T_base_optical for any mount.
    m = CameraMount(0.3, -0.2, 1.1, 0.05, 0.4, -2.0)
    assert np.allclose(list(mount_from_matrix(m.T_base_optical()).to_dict().values()), list(m.to_dict().values()))


@pytest.mark.parametrize("seq", ["0", "1"])
def test_poses_match_ground_truth(coda_dir: Path, seq: str):
    """Sequence 0 has only poses/dense (exact, LeGO-LOAM's frame); sequence 1 has a drifting dense
    file and an exact dense_global one in a shared map frame: the reader takes dense_global, and
    the poses match the truth after one rigid 2D alignment (the map frame is a yaw and offset away)."""
    truth = load_true_poses(coda_dir / f"truth/coda_{seq}.poses.parquet")
    with open_log(coda_dir / f"coda/timestamps/{seq}.txt", "s", CODA) as log:
        recs = [r for _, r in log.read({"odom": "poses", "image": "cam0"}, want_image=lambda i: False)]
    poses = [r for r in recs if isinstance(r, PoseMsg)]
    images = [r for r in recs if isinstance(r, ImageMsg)]
    assert len(poses) == len(images) >= 190 and not [r for r in recs if isinstance(r, BadMsg)]
    assert [p.header_ns for p in poses] == [i.header_ns for i in images]
    t = np.array([p.header_ns for p in poses])
    xyw = np.array([(p.x_m, p.y_m, p.yaw_rad) for p in poses])

    def align(x, y, yaw):
        """Poses in the frame where the first reader pose is the first true pose."""
        x0, y0, w0 = xyw[0]
        tx, ty, tw = (float(v) for v in truth.at(t[0]))
        dw = tw - w0
        c, s = np.cos(dw), np.sin(dw)
        return tx + c * (x - x0) - s * (y - y0), ty + s * (x - x0) + c * (y - y0), yaw + dw

    if seq == "0":  # LeGO-LOAM's origin is the first pose itself: no alignment at all
        tx, ty, tw = truth.at(t[0])
        assert abs(xyw[0, 0] - tx) < 1e-6 and abs(xyw[0, 1] - ty) < 1e-6
    x, y, yaw = align(xyw[:, 0], xyw[:, 1], xyw[:, 2])
    tx, ty, tw = truth.at(t)
    assert np.hypot(x - tx, y - ty).max() < 1e-5  # 8 decimals in the file
    assert np.degrees(np.abs(np.angle(np.exp(1j * (yaw - tw))))).max() < 1e-4

    # Through the ingest: at the 20 Hz ticks (every other tick within 0.3 ms jitter of a pose) and between.
    result = _ingest(coda_dir, seq)
    assert result.quarantine.num_rows == 0
    ((_, tl),) = result.timelines.items()
    tt = tl["t_ns"].to_numpy()
    x, y, yaw = align(tl["x_m"].to_numpy(), tl["y_m"].to_numpy(), tl["yaw_rad"].to_numpy())
    tx, ty, tw = truth.at(tt)
    err = np.hypot(x - tx, y - ty)
    near = np.abs(tl["frame_offset_ns"].to_numpy()) < 2_000_000
    assert near.sum() > 150 and err[near].max() < 1e-3 and err.max() < 3e-3  # between 10 Hz poses: a chord
    assert np.degrees(np.abs(np.angle(np.exp(1j * (yaw - tw)))))[near].max() < 0.01
    assert tl.num_rows > 350


def _scene_renderer(job, camera, mount) -> Renderer:
    """The generator's scene of ``job`` (as generate.run_job builds it) seen through camera + mount."""
    truth = synthesize_log(job.spec)
    xs, ys = truth.poses.x_m, truth.poses.y_m
    m = 40.0
    scene = make_scene(
        np.random.default_rng(list(job.spec.seed) + [7]), (xs.min() - m, ys.min() - m, xs.max() + m, ys.max() + m)
    )
    scene = replace(scene, posts=_posts_clear_of_path(scene.posts, xs, ys))
    return Renderer(camera, mount, scene)


def test_frames_through_the_video_stage_look_like_the_scene(coda_dir: Path, tmp_path: Path):
    ref = _ref(coda_dir)
    episodes = sorted(_ingest(coda_dir).timelines.items())
    result = undistort_log(ref.path, CODA, episodes, None, None, tmp_path, source=ref.source)
    assert result.problems == []
    ((ep_id, tl),) = episodes
    rows = pq.read_table(result.paths[ep_id]).to_pylist()
    assert len(rows) == tl.num_rows
    # The renderer's own view: the target pinhole at the lens, level, pitched down as the dataset says.
    with open_log(ref.path, ref.source, CODA) as log:
        calibration = calibration_from_document(log.release_calibration(), "coda")
    view = dataset_view(CODA, calibration)
    assert view.pitch_down_deg == 9.0
    lens = calibration.mount
    job = plan_logs(SampleDataConfig(out=coda_dir, **CFG))[0]
    truth = load_true_poses(coda_dir / "truth/coda_0.poses.parquet")
    stamps = (coda_dir / "coda/timestamps/0.txt").read_text().split()
    frame_ns = {i: int(s.replace(".", "")) * 1000 for i, s in enumerate(stamps)}

    def psnr_db(pitch_error_deg: float) -> list[float]:
        """PSNR of the stage's frames against the view rendered at a mount ``pitch_error_deg`` off,
        both blurred by 1.5 px: the 204 px source is upsampled into the 352 px view."""
        pitch = np.radians(view.pitch_down_deg + pitch_error_deg)
        renderer = _scene_renderer(job, view.camera, CameraMount(lens.x_m, lens.y_m, lens.z_m, 0.0, pitch, 0.0))
        out = []
        for r in range(20, len(rows), 60):
            t = frame_ns[int(tl["frame_index"][r].as_py())]
            x, y, yaw = (float(v) for v in truth.at(t))
            want = renderer.render(x, y, yaw, (t - job.spec.t0_ns) * 1e-9)
            got = cv2.imdecode(np.frombuffer(rows[r]["jpeg"], np.uint8), cv2.IMREAD_COLOR)
            out.append(cv2.PSNR(cv2.GaussianBlur(got, (0, 0), 1.5), cv2.GaussianBlur(want, (0, 0), 1.5)))
        return out

    right, off = psnr_db(0.0), psnr_db(1.0)
    assert min(right) > 28.0, right
    assert max(off) < min(right) - 5.0, (right, off)  # one degree of mount error shows


def test_a_missing_image_costs_only_its_frame(coda_dir: Path, tmp_path: Path):
    root = _copy(coda_dir, tmp_path)
    (root / "coda/2d_rect/cam0/0/2d_rect_cam0_0_60.jpg").unlink()
    result = _ingest(root)
    assert "undecodable_message" in _reasons(result)
    (row,) = [r for r in result.quarantine.to_pylist() if r["reason"] == "undecodable_message"]
    assert "2d_rect_cam0_0_60.jpg" in row["detail"]
    full = sum(t.num_rows for t in _ingest(coda_dir).timelines.values())
    assert sum(t.num_rows for t in result.timelines.values()) >= full - 10
    assert all(60 not in t["frame_index"].to_pylist() for t in result.timelines.values())


def test_malformed_and_nan_pose_rows_cost_only_themselves(coda_dir: Path, tmp_path: Path):
    root = _copy(coda_dir, tmp_path)
    path = root / "coda/poses/dense/0.txt"
    lines = path.read_text().splitlines(keepends=True)
    lines[50] = " ".join(lines[50].split()[:6]) + "\n"  # a short row
    lines[51] = lines[51].replace(lines[51].split()[2], "abc", 1)
    f = lines[120].split()
    lines[120] = " ".join([f[0], "nan", *f[2:]]) + "\n"
    path.write_text("".join(lines))
    result = _ingest(root)
    reasons = _reasons(result)
    assert "undecodable_message" in reasons and "nan_pose" in reasons
    (bad,) = [r for r in result.quarantine.to_pylist() if r["reason"] == "undecodable_message"]
    assert "2 message(s)" in bad["detail"] and "row 50 has 6 fields" in bad["detail"]
    assert sum(t.num_rows for t in result.timelines.values()) > 300


def test_a_missing_or_unreadable_pose_file_loses_the_log(coda_dir: Path, tmp_path: Path):
    root = _copy(coda_dir, tmp_path)
    (root / "coda/poses/dense/0.txt").unlink()
    assert _reasons(_ingest(root)) == ["missing_topic"]
    # Sequence 1 falls back to dense (drifting) when dense_global is gone: it still ingests.
    (root / "coda/poses/dense_global/1.txt").unlink()
    assert _ingest(root, "1").quarantine.num_rows == 0


def test_a_short_timestamp_file_keeps_the_timed_frames(coda_dir: Path, tmp_path: Path):
    root = _copy(coda_dir, tmp_path)
    path = root / "coda/timestamps/0.txt"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:150]))
    result = _ingest(root)
    (row,) = result.quarantine.to_pylist()
    assert row["reason"] == "unreadable" and "no time" in row["detail"] and "frames 150.." in row["detail"]
    ((_, tl),) = result.timelines.items()
    assert max(tl["frame_index"].to_pylist()) == 149 and tl.num_rows > 280


def test_missing_or_bad_calibration_through_the_video_stage(coda_dir: Path, tmp_path: Path):
    root = _copy(coda_dir, tmp_path / "src")
    episodes = sorted(_ingest(root).timelines.items())
    ref = _ref(root)
    cal = root / "coda/calibrations/0"
    (cal / "calib_cam0_intrinsics.yaml").rename(cal / "moved.yaml")
    lost = undistort_log(ref.path, CODA, episodes, None, None, tmp_path / "a", source=ref.source)
    assert {q["reason"] for q in lost.quarantine.to_pylist()} == {"missing_calibration"}
    (cal / "calib_cam0_intrinsics.yaml").write_text(
        "image_width: 204\nprojection_matrix: {rows: 3, cols: 3, data: [1]}\n"
    )
    lost = undistort_log(ref.path, CODA, episodes, None, None, tmp_path / "b", source=ref.source)
    assert {q["reason"] for q in lost.quarantine.to_pylist()} == {"bad_calibration"}
    # The poses need calib_os1_to_base.yaml: without it the ingest cannot put them on the base.
    (cal / "calib_os1_to_base.yaml").unlink()
    assert _reasons(_ingest(root)) == ["missing_calibration"]


def test_the_log_itself_missing_or_without_images(coda_dir: Path, tmp_path: Path):
    root = _copy(coda_dir, tmp_path)
    shutil.rmtree(root / "coda/2d_rect/cam0/0")
    assert _reasons(_ingest(root)) == ["missing_topic"]
    (root / "coda/timestamps/0.txt").unlink()
    assert _reasons(_ingest(root)) == ["unreadable_file"]  # the ingest stage finds the log gone


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "manifest.json"
    }


def test_regeneration_is_byte_identical(coda_dir: Path, tmp_path: Path):
    generate(SampleDataConfig(out=tmp_path, **CFG), progress=False)
    first, again = _tree_digest(coda_dir), _tree_digest(tmp_path)
    assert len(first) > 400 and first == again
