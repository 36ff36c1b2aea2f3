"""FrodoBots-2K rides: a generated ride in the release layout (CSVs + HLS front camera) reads back
through the frodobots reader with the MBRA converter's odometry, against ground truth; its frames
go through the video stage; bad rides cost only what is bad; the sample regenerates byte for byte."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.logs.messages import BadMsg, GpsMsg, ImageMsg, PoseMsg
from fleetdata.pipeline.logs.releases.frodobots import READER
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, _posts_clear_of_path, generate
from fleetdata.pipeline.sample_data.logs import synthesize_log
from fleetdata.pipeline.sample_data.releases import frodobots as sample
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.scene import make_scene
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.pipeline.video.camera import CameraMount
from fleetdata.pipeline.video.stage import dataset_view, packaged_mount, undistort_log
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef

REGISTRY = packaged_registry()
DS = REGISTRY.datasets["frodobots"]
CFG = dict(seed=3, minutes=0.34, width=320, height=180, datasets=("frodobots",))
RIDE = sample.ride_folder()
ROLES = {"odom": "odometry", "gps": "gps", "image": "front_camera"}


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("frodobots")
    generate(SampleDataConfig(out=root, **CFG), progress=False)
    return root


def _records(ride: Path) -> list:
    with READER(ride, ride.name, DS) as log:
        return list(log.read(ROLES))


def _of(records, role: str, kind: type) -> list:
    return [r for k, r in records if k == role and isinstance(r, kind)]


def _table(path: Path) -> dict[str, np.ndarray]:
    t = pacsv.read_csv(path)
    return {n: t.column(n).to_numpy() for n in t.column_names}


def _truth(out: Path):
    return load_true_poses(out / f"truth/{Path(RIDE).name}.poses.parquet")


def _in_ride_frame(truth, t_ns: np.ndarray, t_origin_ns: int):
    """True poses at ``t_ns`` in the odometry's frame: the converter's origin is the first row."""
    x0, y0, yaw0 = truth.at(t_origin_ns)
    x, y, yaw = truth.at(t_ns)
    c, s = np.cos(yaw0), np.sin(yaw0)
    return c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0), yaw - yaw0


def _heading_error_bound_m(truth, t_ns: np.ndarray) -> float:
    """What the converter's scheme (new heading over the whole row) can be off by at most: the sum
    over rows of |chord| * sin(|turn| / 2)."""
    x, y, yaw = truth.at(t_ns)
    return float(np.sum(np.hypot(np.diff(x), np.diff(y)) * np.sin(np.abs(np.diff(yaw)) / 2)))


def test_the_generator_writes_the_release_layout(out: Path):
    ride = out / RIDE
    rid = "38222"
    assert ride.name.startswith(f"ride_{rid}_")
    control = (ride / f"control_data_{rid}.csv").read_text().splitlines()
    assert control[0] == "linear,angular,rpm_1,rpm_2,rpm_3,rpm_4,timestamp" and len(control) > 190
    assert (ride / f"front_camera_timestamps_{rid}.csv").read_text().startswith("frame_id,timestamp\n0,17")
    gps = _table(ride / f"gps_data_{rid}.csv")
    assert gps["timestamp"].dtype == np.int64 and gps["timestamp"][0] > 1.7e12  # Unix milliseconds
    c = _table(ride / f"control_data_{rid}.csv")
    assert np.abs(c["linear"]).max() <= 1.0 and np.abs(c["angular"]).max() <= 1.0  # fractions of the maximum
    assert c["rpm_1"].dtype == np.int64 and np.array_equal(c["rpm_1"], c["rpm_3"])
    playlist = next((ride / "recordings").glob("*__uid_s_1000__uid_e_video.m3u8")).read_text().splitlines()
    segments = [line for line in playlist if line.endswith(".ts")]
    assert playlist[0] == "#EXTM3U" and playlist[-1] == "#EXT-X-ENDLIST" and len(segments) == 6
    first = (ride / "recordings" / segments[2]).read_bytes()
    assert first[0] == 0x47 and first[188] == 0x47  # MPEG-TS packets
    with READER(ride, "ride", DS) as log:
        (pkt, *_) = (r for _, r in log.read({"image": "front_camera"}) if isinstance(r, ImageMsg))
    assert b"\x00\x00\x00\x01\x67" in pkt.data[:64] or b"\x00\x00\x01\x67" in pkt.data[:64]  # SPS in band


def test_odometry_is_the_converters_and_matches_the_truth(out: Path):
    """Yaw exact at every control row (the commands are the truth's turn per row); position within
    the converter's own scheme error (measured ~1 cm over this 20 s ride, bound computed)."""
    ride = out / RIDE
    records = _records(ride)
    poses = _of(records, "odom", PoseMsg)
    c = _table(ride / "control_data_38222.csv")
    row_ns = np.round(c["timestamp"] * 1e6).astype(np.int64) * 1000 - 500_000_000  # stamps - 0.5 s
    t = np.array([p.header_ns for p in poses])
    assert len(poses) == len(row_ns) - 1 and np.array_equal(t, row_ns[1:])  # the origin row is no pose
    x, y, yaw = (np.array([getattr(p, k) for p in poses]) for k in ("x_m", "y_m", "yaw_rad"))
    tx, ty, tyaw = _in_ride_frame(_truth(out), t, int(row_ns[0]))
    assert np.degrees(np.abs(yaw - tyaw)).max() < 1e-6
    err = np.hypot(x - tx, y - ty)
    bound = _heading_error_bound_m(_truth(out), row_ns)
    assert err.max() <= bound + 1e-6 and err.max() < 0.03, (err.max(), bound)
    # The converter's step: heading first, then v * dt along it.
    v = 0.83 * c["linear"][:-1]
    step = np.hypot(np.diff(np.r_[0.0, x]), np.diff(np.r_[0.0, y]))
    assert np.allclose(step, np.abs(v) * np.diff(c["timestamp"]), atol=1e-9)


def test_frames_and_fixes_take_their_tables_times(out: Path):
    ride = out / RIDE
    records = _records(ride)
    assert not _of(records, "image", BadMsg) and not _of(records, "odom", BadMsg)
    frames = _of(records, "image", ImageMsg)
    cam = _table(ride / "front_camera_timestamps_38222.csv")
    assert [f.index for f in frames] == list(range(len(frames))) and len(frames) == len(cam["timestamp"])
    assert np.array_equal([f.header_ns for f in frames], np.round(cam["timestamp"] * 1e6).astype(np.int64) * 1000)
    fixes = _of(records, "gps", GpsMsg)
    gps = _table(ride / "gps_data_38222.csv")
    assert [g.header_ns for g in fixes] == (gps["timestamp"] * 1_000_000).tolist()
    assert [g.lat_deg for g in fixes] == gps["latitude"].tolist()


def test_ingest_timeline_follows_the_truth(out: Path):
    ride = out / RIDE
    result = ingest_log(
        SourceRef(ride, RIDE, "frodobots", "frodobot-6260be", None), REGISTRY.datasets, REGISTRY.embodiments
    )
    assert result.quarantine.num_rows == 0
    (row,) = result.episodes.to_pylist()
    assert row["dataset_id"] == DS.id and row["embodiment_id"] == 7 and row["has_gps"] and row["duration_s"] > 19
    tl = result.timelines[row["episode_id"]]
    c = _table(ride / "control_data_38222.csv")
    origin_ns = int(np.round(c["timestamp"][0] * 1e6)) * 1000 - 500_000_000
    t = tl["t_ns"].to_numpy()
    tx, ty, tyaw = _in_ride_frame(_truth(out), t, origin_ns)
    # 10 Hz poses interpolated to 20 Hz ticks: exact yaw where the turn rate is constant, else off
    # by the yaw acceleration's curvature (< 0.2 deg); position: the scheme's error plus a chord.
    dyaw = np.angle(np.exp(1j * (tl["yaw_rad"].to_numpy() - tyaw)))
    assert np.degrees(np.abs(dyaw)).max() < 0.2
    assert np.median(np.degrees(np.abs(dyaw))) < 0.01
    assert np.hypot(tl["x_m"].to_numpy() - tx, tl["y_m"].to_numpy() - ty).max() < 0.03


def _oracle_scene(out: Path):
    (job,) = sample.plan_jobs(SampleDataConfig(out=out, **CFG))
    truth = synthesize_log(job.spec)
    xs, ys = truth.poses.x_m, truth.poses.y_m
    scene = make_scene(
        np.random.default_rng([*job.spec.seed, 7]), (xs.min() - 40, ys.min() - 40, xs.max() + 40, ys.max() + 40)
    )
    return replace(scene, posts=_posts_clear_of_path(scene.posts, xs, ys)), truth


def test_frames_go_through_the_video_stage_and_show_the_scene(out: Path, tmp_path: Path):
    ride = out / RIDE
    ref = SourceRef(ride, RIDE, "frodobots", "frodobot-6260be", None)
    episodes = sorted(ingest_log(ref, REGISTRY.datasets, REGISTRY.embodiments).timelines.items())
    result = undistort_log(ride, DS, episodes, None, None, tmp_path, source=RIDE)
    assert result.problems == []
    ((ep_id, timeline),) = episodes
    rows = pq.read_table(result.paths[ep_id]).to_pylist()
    assert len(rows) >= timeline.num_rows - 4  # ticks far from a frame (dropped ones) have none
    scene, truth = _oracle_scene(out)
    view = dataset_view(DS, None)
    m = packaged_mount(DS)
    oracle = Renderer(view.camera, CameraMount(m.x_m, m.y_m, m.z_m, 0.0, np.radians(view.pitch_down_deg), 0.0), scene)
    t_ns = timeline["t_ns"].to_numpy() + timeline["frame_offset_ns"].to_numpy()
    half = lambda im: cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_AREA)  # noqa: E731
    good, wrong = [], []
    for r in rows[10::80]:
        img = cv2.imdecode(np.frombuffer(r["jpeg"], np.uint8), cv2.IMREAD_COLOR)
        t = int(t_ns[r["tick"]])
        x, y, yaw = truth.poses.at(t)
        for turn, into in ((0.0, good), (0.15, wrong)):  # the right pose, and one turned 8.6 deg
            ref_img = oracle.render(float(x), float(y), float(yaw) + turn, (t - truth.spec.t0_ns) * 1e-9)
            into.append(cv2.PSNR(half(img), half(ref_img)))
    assert min(good) > 22.0 and min(g - w for g, w in zip(good, wrong)) > 3.0, (good, wrong)


def _copy(out: Path, tmp_path: Path) -> Path:
    ride = tmp_path / RIDE
    shutil.copytree(out / RIDE, ride)
    return ride


def _segments(ride: Path) -> list[Path]:
    playlist = next((ride / "recordings").glob("*.m3u8"))
    return [ride / "recordings" / line for line in playlist.read_text().splitlines() if line.endswith(".ts")]


def _ingest(ride: Path):
    return ingest_log(
        SourceRef(ride, RIDE, "frodobots", "frodobot-6260be", None), REGISTRY.datasets, REGISTRY.embodiments
    )


def _frames_keep_their_times(out: Path, ride: Path, lost_segment: int) -> None:
    """Every frame read after the damage carries the time of the very frame it is."""
    full = _of(_records(out / RIDE), "image", ImageMsg)
    got = _of(_records(ride), "image", ImageMsg)
    by_data = {f.data: f.header_ns for f in full}
    assert all(by_data[f.data] == f.header_ns for f in got)
    per_segment = 80
    assert len(full) - per_segment - 2 <= len(got) < len(full)
    assert any(f.header_ns > full[(lost_segment + 1) * per_segment].header_ns for f in got)


@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_a_bad_segment_costs_only_its_frames(out: Path, tmp_path: Path, damage: str):
    ride = _copy(out, tmp_path)
    seg = _segments(ride)[2]
    if damage == "missing":
        seg.unlink()
    else:
        seg.write_bytes(seg.read_bytes()[: seg.stat().st_size // 3 + 17])  # mid-packet
    _frames_keep_their_times(out, ride, 2)
    result = _ingest(ride)
    reasons = {q["reason"] for q in result.quarantine.to_pylist()}
    assert "undecodable_message" in reasons and result.timelines
    assert sum(t.num_rows for t in result.timelines.values()) >= 300


def test_a_playlist_naming_a_missing_file_and_a_missing_first_segment(out: Path, tmp_path: Path):
    ride = _copy(out, tmp_path)
    playlist = next((ride / "recordings").glob("*.m3u8"))
    lines = playlist.read_text().splitlines()
    lines[8:8] = ["#EXTINF:4.000,", "never_recorded__uid_s_1000__uid_e_video_20240501013655000.ts"]
    playlist.write_text("\n".join(lines) + "\n")
    records = _records(ride)
    assert len(_of(records, "image", BadMsg)) == 1
    assert [f.header_ns for f in _of(records, "image", ImageMsg)] == [
        f.header_ns for f in _of(_records(out / RIDE), "image", ImageMsg)
    ]
    ride = _copy(out, tmp_path / "leading")
    _segments(ride)[0].unlink()  # a leading gap: placed by the missing segment's #EXTINF
    _frames_keep_their_times(out, ride, 0)


def test_nan_rows_are_dropped_as_the_converter_does(out: Path, tmp_path: Path):
    ride = _copy(out, tmp_path)
    path = ride / "control_data_38222.csv"
    lines = path.read_text().splitlines()
    for k in (50, 90):  # one apart: two in a row would be a 300 ms odometry gap, which splits
        cells = lines[k].split(",")
        cells[0] = "nan" if k == 50 else ""
        lines[k] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    records = _records(ride)
    assert [b.index for b in _of(records, "odom", BadMsg)] == [49, 89]
    assert len(_of(records, "odom", PoseMsg)) == len(_of(_records(out / RIDE), "odom", PoseMsg)) - 2
    result = _ingest(ride)
    assert [q["reason"] for q in result.quarantine.to_pylist()] == ["undecodable_message"]


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        ("drop_column", "wrong_schema"),
        ("text_cell", "wrong_schema"),
        ("no_control", "unreadable"),
        ("no_camera_table", "unreadable"),
        ("no_playlist", "unreadable"),
    ],
)
def test_an_unusable_ride_is_quarantined_with_its_reason(out: Path, tmp_path: Path, damage: str, reason: str):
    ride = _copy(out, tmp_path)
    control = ride / "control_data_38222.csv"
    if damage == "drop_column":
        control.write_text("\n".join(",".join(line.split(",")[1:]) for line in control.read_text().splitlines()))
    elif damage == "text_cell":
        header, first, *rest = control.read_text().splitlines()
        control.write_text("\n".join([header, "fast," + first.split(",", 1)[1], *rest]))
    elif damage == "no_control":
        control.unlink()
    elif damage == "no_camera_table":
        (ride / "front_camera_timestamps_38222.csv").unlink()
    else:
        next((ride / "recordings").glob("*.m3u8")).unlink()
    result = _ingest(ride)
    assert [q["reason"] for q in result.quarantine.to_pylist()] == [reason]
    assert not result.timelines


def test_the_sample_regenerates_byte_identical(out: Path, tmp_path: Path):
    again = tmp_path / "again"
    generate(SampleDataConfig(out=again, **CFG), progress=False)
    files = sorted(p.relative_to(out) for p in (out / "frodobots").rglob("*") if p.is_file())
    assert len(files) == 11
    for rel in [*files, Path(f"truth/{Path(RIDE).name}.poses.parquet")]:
        assert (again / rel).read_bytes() == (out / rel).read_bytes(), rel
