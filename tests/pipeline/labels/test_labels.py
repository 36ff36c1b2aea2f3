"""Labels against ground truth: trajectories, VO, goals (GPS and odometry), flags and tags.

Expected values are computed from the generator's exact poses (``TruePoses.at``) at the tick
times, never from the pipeline's own timeline.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.ingest.run import ingest_sources
from fleetdata.pipeline.labels.stage import LabelConfig, label_episode
from fleetdata.pipeline.sample_data.logs import enu_to_wgs84
from fleetdata.pipeline.sample_data.trajectory import Commands, TruePoses, integrate
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.tables import TICK_NS
from fleetdata.schemas.validate import conform
from tests.builds import sample_refs

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
T0 = 1_700_000_000_000_000_000
XY_TOL_M, YAW_TOL_DEG = 0.01, 0.1
WAYPOINT_NS = 200_000_000


def _vectors(table: pa.Table, name: str, width: int) -> np.ndarray:
    return table.column(name).combine_chunks().flatten().to_numpy().reshape(table.num_rows, -1, width)


def _goal(table: pa.Table) -> np.ndarray:
    return _vectors(table, "goal_xy_m", 2)[:, 0]


def _in_frame(x0, y0, yaw0, x, y, yaw) -> np.ndarray:
    """Poses (x, y, yaw) in the robot frames (x0, y0, yaw0), broadcasting: (..., 3)."""
    c, s = np.cos(yaw0), np.sin(yaw0)
    dx, dy = x - x0, y - y0
    return np.stack(np.broadcast_arrays(c * dx + s * dy, -s * dx + c * dy, yaw - yaw0), axis=-1)


def expected_traj(truth: TruePoses, t_ns: np.ndarray) -> np.ndarray:
    """True (dx, dy, dθ) at t+0.2 … t+4.0 s in the robot frame at t: (m, 20, 3)."""
    x0, y0, a0 = (v[:, None] for v in truth.at(t_ns))
    return _in_frame(x0, y0, a0, *truth.at(t_ns[:, None] + WAYPOINT_NS * np.arange(1, 21)))


def expected_vo(truth: TruePoses, t_ns: np.ndarray, stride: int = 1) -> np.ndarray:
    """True frame-to-frame motion between the context ticks t-10·stride, …, t, in the earlier frame: (m, 10, 3)."""
    x, y, a = truth.at(t_ns[:, None] + stride * TICK_NS * np.arange(-10, 1))
    return _in_frame(x[:, :-1], y[:, :-1], a[:, :-1], x[:, 1:], y[:, 1:], a[:, 1:])


def true_distinct_frames(camera: dict, t_ns: np.ndarray, stride: int) -> list[int]:
    """Per target time, how many distinct camera images (the generator's capture stamps, nearest to
    each of the 11 context tick times) its context shows."""
    dropped = set(camera["dropped_stamp_ns"])
    stamps = np.array(sorted(s for s in camera["stamp_ns"] if s not in dropped), np.int64)
    out = []
    for t in t_ns.tolist():
        nearest = set()
        for k in range(-10, 1):
            tick_ns = t + k * stride * TICK_NS
            i = int(np.searchsorted(stamps, tick_ns))
            nearest.add(min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - tick_ns)))
        out.append(len(nearest))
    return out


def assert_close_to_truth(
    got: np.ndarray, want: np.ndarray, xy_m: float = XY_TOL_M, yaw_deg: float = YAW_TOL_DEG
) -> None:
    assert np.abs(got[..., :2] - want[..., :2]).max() < xy_m
    assert np.degrees(np.abs(got[..., 2] - want[..., 2])).max() < yaw_deg


@pytest.fixture(scope="module")
def labelled(sample_dir: Path, sample_manifest, tmp_path_factory) -> list[dict]:
    """Every sample-data episode ingested and labelled, with its truth."""
    out = tmp_path_factory.mktemp("labels_ingest")
    ingest_sources(sample_refs(sample_dir), DATASETS, EMBODIMENTS, out, progress=False)
    names = {log["path"]: log["name"] for log in sample_manifest["logs"]}
    eps = []
    for row in pq.read_table(out / "episodes.parquet").to_pylist():
        timeline = pq.read_table(out / "timeline" / f"{row['episode_id']}.parquet")
        name = names[row["source"]]
        eps.append(
            {
                "row": row,
                "timeline": timeline,
                "result": label_episode(row, timeline),
                "truth": load_true_poses(sample_dir / "truth" / f"{name}.poses.parquet"),
                "meta": json.loads((sample_dir / "truth" / f"{name}.json").read_text()),
            }
        )
    return eps


def test_trajectories_and_vo_match_ground_truth_through_turns_and_yaw_wrap(labelled):
    turning = wrapping = 0
    for ep in labelled:
        s = ep["result"].samples
        assert s.num_rows > 200
        t_ns = s.column("t_ns").to_numpy()
        want = expected_traj(ep["truth"], t_ns)
        assert_close_to_truth(_vectors(s, "traj_m", 3), want)
        assert_close_to_truth(_vectors(s, "vo", 3), expected_vo(ep["truth"], t_ns))
        turning += int((np.abs(want[:, -1, 2]) > 1.0).sum())
        # The true heading crosses ±π inside the horizon (wrapped heading changes sign near ±π).
        _, _, a0 = ep["truth"].at(t_ns)
        wrapped = np.angle(np.exp(1j * (a0[:, None] + want[:, :, 2])))
        wrapping += int((np.abs(np.diff(wrapped, axis=1)) > np.pi).any(axis=1).sum())
    assert turning > 50 and wrapping > 20, "the checked samples include real turns and ±π crossings"


def _drive(segments: list[tuple[float, float, float]], yaw0_rad: float = 0.0) -> TruePoses:
    """Exact poses for piecewise-constant (duration_s, v_mps, w_radps) commands from T0."""
    dt_ns = 5_000_000
    v = np.concatenate([np.full(int(round(d * 200)), v) for d, v, _ in segments] + [[0.0]])
    w = np.concatenate([np.full(int(round(d * 200)), w) for d, _, w in segments] + [[0.0]])
    return integrate(Commands(T0, dt_ns, v, w), yaw0_rad=yaw0_rad)


ROW = {
    "episode_id": "synthetic0000000",
    "dataset": "scand_jackal",
    "dataset_id": 1,
    "embodiment_id": 1,
    "robot_instance": "jackal-01",
    "split": "train",
    "camera_rate_hz": 15.0,
    "odom_rate_hz": 50.0,
}


def _timeline(
    truth: TruePoses,
    *,
    valid: np.ndarray | None = None,
    mode: np.ndarray | None = None,
    latlon: tuple[np.ndarray, np.ndarray] | None = None,
    wrap_yaw: bool = False,
    odom_transform: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> pa.Table:
    """A TIMELINE table sampled from truth at 20 Hz; ``odom_transform`` = (theta, x, y) moves the
    odometry frame rigidly (the labels must not change)."""
    t = T0 + TICK_NS * np.arange((truth.t_end_ns - T0) // TICK_NS + 1, dtype=np.int64)
    n = len(t)
    x, y, yaw = truth.at(t)
    th, ox, oy = odom_transform
    x, y, yaw = np.cos(th) * x - np.sin(th) * y + ox, np.sin(th) * x + np.cos(th) * y + oy, yaw + th
    if wrap_yaw:
        yaw = np.angle(np.exp(1j * yaw))
    lat, lon = latlon if latlon is not None else (np.full(n, np.nan), np.full(n, np.nan))
    return conform(
        pa.table(
            {
                "episode_id": [ROW["episode_id"]] * n,
                "tick": np.arange(n, dtype=np.int32),
                "t_ns": t,
                "x_m": x,
                "y_m": y,
                "yaw_rad": yaw,
                "v_mps": np.zeros(n, np.float32),
                "w_radps": np.zeros(n, np.float32),
                "lat_deg": pa.array(lat, mask=np.isnan(lat)),
                "lon_deg": pa.array(lon, mask=np.isnan(lon)),
                "control_mode": np.full(n, -1, np.int8) if mode is None else mode.astype(np.int8),
                "frame_index": np.arange(n, dtype=np.int32),
                "frame_offset_ns": np.zeros(n, np.int64),
                "valid": np.ones(n, bool) if valid is None else valid,
            }
        ),
        "timeline",
    )


def test_continuous_heading_from_wrapped_input_and_frame_invariance():
    # Spinning while driving from a heading just below π: the heading wraps every 5.2 s.
    truth = _drive([(25.0, 0.5, 1.2)], yaw0_rad=3.0)
    plain = label_episode(ROW, _timeline(truth)).samples
    moved = label_episode(ROW, _timeline(truth, wrap_yaw=True, odom_transform=(2.5, 100.0, -50.0))).samples
    want = expected_traj(truth, plain.column("t_ns").to_numpy())
    for s in (plain, moved):
        traj = _vectors(s, "traj_m", 3)
        # Sampled from exact poses, only float32 storage separates labels from truth.
        assert_close_to_truth(traj, want, 1e-5, 1e-4)
        assert_close_to_truth(_vectors(s, "vo", 3), expected_vo(truth, s.column("t_ns").to_numpy()), 1e-6, 1e-4)
        assert np.allclose(traj[:, -1, 2], 4.8, atol=1e-6), "dθ is continuous past π"
        assert np.all(np.diff(traj[:, :, 2], axis=1) > 0)
    assert np.abs(_goal(plain) - _goal(moved)).max() < 1e-5


def test_a_strided_context_spans_stride_ticks_per_frame_on_real_logs(labelled):
    stride = 3
    for ep in labelled:
        one, tl = ep["result"].samples, ep["timeline"]
        s = label_episode(ep["row"], tl, context_stride=stride).samples
        valid = tl.column("valid").to_numpy()
        assert s.column("tick").to_pylist() == [
            t for t in range(10 * stride, tl.num_rows - 80) if valid[t - 10 * stride : t + 1].all()
        ]
        assert set(s.column("context_stride").to_pylist()) == {stride}
        t_ns = s.column("t_ns").to_numpy()
        assert_close_to_truth(_vectors(s, "vo", 3), expected_vo(ep["truth"], t_ns, stride))
        # Only the context follows the stride: the targets' other labels are those at stride 1.
        same = np.isin(one.column("tick").to_numpy(), s.column("tick").to_numpy())
        for name in ("traj_m", "goal_xy_m", "goal_source", "stationary", "near_intervention"):
            assert one.column(name).filter(same).equals(s.column(name)), name
        assert s.column("context_distinct_frames").to_pylist() == true_distinct_frames(
            ep["meta"]["camera"], t_ns, stride
        )
        if ep["row"]["dataset"] == "scand_jackal":  # 15 Hz: 150 ms apart, no two ticks share an image
            assert set(s.column("context_distinct_frames").to_pylist()) == {11}


def test_context_distinct_frames_count_the_camera_images_behind_the_context(labelled):
    jackal = [ep for ep in labelled if ep["row"]["dataset"] == "scand_jackal"]
    fleet = [ep for ep in labelled if ep["row"]["dataset"] == "fleet"]
    assert jackal and fleet
    for ep in jackal:
        s, tl = ep["result"].samples, ep["timeline"]
        distinct = s.column("context_distinct_frames").to_pylist()
        assert set(s.column("context_stride").to_pylist()) == {1}
        frame_index = tl.column("frame_index").to_pylist()
        assert distinct == [len({frame_index[t - k] for k in range(11)}) for t in s.column("tick").to_pylist()]
        assert distinct == true_distinct_frames(ep["meta"]["camera"], s.column("t_ns").to_numpy(), 1)
        # 15 Hz behind 20 Hz ticks: 0.5 s of context shows 1 + 7.5 images on average, never 11.
        assert max(distinct) < 11 and 8 <= np.mean(distinct) <= 9
    for ep in fleet:  # 20 Hz: every context tick its own image
        assert set(ep["result"].samples.column("context_distinct_frames").to_pylist()) == {11}


def test_a_changed_stride_changes_the_labels_input_hash():
    truth = _drive([(12.0, 1.0, 0.1)])
    tl = _timeline(truth)
    hashes = [label_episode(ROW, tl, context_stride=s).partial.inputs for s in (1, 1, 2)]
    assert hashes[0] == hashes[1] != hashes[2]
    with pytest.raises(ValueError, match="context_stride"):
        label_episode(ROW, tl, context_stride=0)


def test_a_sample_needs_eleven_valid_context_ticks_and_the_whole_horizon():
    truth = _drive([(12.0, 1.0, 0.1)])
    valid = np.ones(241, bool)
    valid[[50, 51, 200]] = False
    s = label_episode(ROW, _timeline(truth, valid=valid)).samples
    n = 241
    want = [t for t in range(10, n - 80) if valid[t - 10 : t + 1].all()]
    assert s.column("tick").to_pylist() == want
    assert 61 not in want and 62 in want and 49 in want and 160 in want  # horizon may hold invalid ticks


def test_odometry_goal_is_the_future_pose_clamped_to_the_episode(labelled):
    cfg = LabelConfig()
    goal_ticks = int(cfg.goal_horizon_s * 20)
    for ep in labelled:
        s, row = ep["result"].samples, ep["row"]
        odo = np.array(s.column("goal_source").to_pylist()) == "odometry"
        tick = s.column("tick").to_numpy().astype(np.int64)[odo]
        t_ns = s.column("t_ns").to_numpy()[odo]
        g_ns = row["t_start_ns"] + TICK_NS * np.minimum(tick + goal_ticks, row["n_ticks"] - 1)
        want = _in_frame(*ep["truth"].at(t_ns), *ep["truth"].at(g_ns))[:, :2]
        assert np.abs(_goal(s)[odo] - want).max() < XY_TOL_M
        if not row["has_gps"]:
            assert odo.all()


def test_gps_goal_uses_the_estimated_enu_rotation(labelled):
    fleet = [ep for ep in labelled if ep["row"]["dataset"] == "fleet"]
    assert fleet
    for ep in fleet:
        res, s, row = ep["result"], ep["result"].samples, ep["row"]
        assert res.goals.has_gps and not res.problems
        gps = np.array(s.column("goal_source").to_pylist()) == "gps"
        assert gps.mean() > 0.4
        rms = s.column("goal_fit_rms_m").to_numpy(zero_copy_only=False)
        # The fit residual is the GPS noise (0.3 m per axis): about 0.42 m.
        assert np.all(np.isnan(rms[~gps])) and 0.25 < np.median(rms[gps]) < 0.6
        tick = s.column("tick").to_numpy().astype(np.int64)[gps]
        g_ns = row["t_start_ns"] + TICK_NS * np.minimum(tick + 160, row["n_ticks"] - 1)
        want = _in_frame(*ep["truth"].at(s.column("t_ns").to_numpy()[gps]), *ep["truth"].at(g_ns))[:, :2]
        err = np.hypot(*(_goal(s)[gps] - want).T)
        # GPS noise is 0.3 m per fix: the goal is as good as one fix, wherever the robot faces.
        assert np.median(err) < 0.45 and err.max() < 1.5


def test_gps_goal_is_exact_with_noise_free_fixes_and_refused_on_a_tiny_track():
    truth = _drive([(6.0, 1.2, 0.0), (5.0, 1.0, 0.5), (8.0, 1.2, -0.2)])
    t = T0 + TICK_NS * np.arange((truth.t_end_ns - T0) // TICK_NS + 1, dtype=np.int64)
    theta, e0, n0 = 1.9, 30.0, -12.0

    def fixes(poses):
        x, y, _ = poses.at(t[t <= poses.t_end_ns])
        east, north = e0 + np.cos(theta) * x - np.sin(theta) * y, n0 + np.sin(theta) * x + np.cos(theta) * y
        lat, lon = enu_to_wgs84(east, north, 37.7749, -122.4194)
        lat[250:290] = np.nan  # an outage: goals there fall back to odometry
        return lat, lon

    res = label_episode(ROW, _timeline(truth, latlon=fixes(truth)))
    s = res.samples
    gps = np.array(s.column("goal_source").to_pylist()) == "gps"
    assert res.goals.has_gps and not res.problems and 0.5 < gps.mean() < 1.0
    tick = s.column("tick").to_numpy().astype(np.int64)
    g_ns = T0 + TICK_NS * np.minimum(tick + 160, len(t) - 1)
    want = _in_frame(*truth.at(s.column("t_ns").to_numpy()), *truth.at(g_ns))[:, :2]
    # The generator's spherical lat/lon differs from WGS84 by a fraction of a percent of distance.
    assert np.abs(_goal(s) - want).max() < 0.05
    outage = np.isnan(fixes(truth)[0])[np.minimum(tick + 160, len(t) - 1)]
    assert not gps[outage].any()

    spin = _drive([(12.0, 0.05, 1.0)])  # a 5 cm circle: the rotation is unobservable
    res = label_episode(ROW, _timeline(spin, latlon=fixes(spin)))
    assert set(res.samples.column("goal_source").to_pylist()) == {"odometry"}
    assert [p.reason for p in res.problems] == ["gps_unusable"] and "spread >= 2.0 m" in res.problems[0].detail


def test_near_intervention_marks_takeovers_and_ignores_glitches(labelled):
    checked_blip = 0
    for ep in (e for e in labelled if e["row"]["dataset"] == "fleet"):
        s = ep["result"].samples
        t_ns = s.column("t_ns").to_numpy()
        near = s.column("near_intervention").to_numpy()
        starts = np.array([iv["start_ns"] for iv in ep["meta"]["interventions"]])
        rel = starts[None, :] - t_ns[:, None]
        # The 10 Hz control topic lags the true takeover by up to 0.15 s.
        surely = ((rel >= 0) & (rel <= 3_850_000_000)).any(axis=1)
        maybe = ((rel >= -150_000_000) & (rel <= 4_000_000_000)).any(axis=1)
        assert near[surely].all() and not near[~maybe].any()
        for blip in ep["meta"]["control_blips_ns"]:
            in_horizon = (blip >= t_ns) & (blip <= t_ns + 4_000_000_000) & ~maybe
            checked_blip += int(in_horizon.sum())
            assert not near[in_horizon].any()
    assert checked_blip > 20


def test_stops_are_kept_and_flagged_reversing_is_excluded_and_counted():
    truth = _drive([(6.0, 1.0, 0.0), (6.0, 0.0, 0.0), (4.0, 0.2, 0.0), (2.0, -0.3, 0.0), (6.0, 1.0, 0.2)])
    tl = _timeline(truth)
    default = label_episode(ROW, tl)
    kept = label_episode(ROW, tl, LabelConfig(keep_reversing=True))
    t_ns = kept.samples.column("t_ns").to_numpy()
    horizon = t_ns[:, None] + 5_000_000 * np.arange(1, 801)
    v, _ = truth.velocity_at(horizon - 1)
    backwards = (v < 0).any(axis=1)
    stopped = (v == 0).all(axis=1)
    rev = kept.samples.column("reversing").to_numpy()
    # Flag boundaries may differ by the 2 cm (0.2 s) detection threshold; away from them exactly.
    assert rev[(v < 0).sum(axis=1) >= 40].all() and not rev[~backwards].any()
    assert kept.samples.num_rows == default.samples.num_rows + int(rev.sum())
    assert not default.samples.column("reversing").to_numpy().any()
    assert default.partial.counts["reversing"] == int(rev.sum()) > 0
    assert kept.partial.counts["targets"] == default.partial.counts["targets"] == default.samples.num_rows
    assert kept.partial.n == default.partial.n
    stationary = kept.samples.column("stationary").to_numpy()
    assert stopped.any() and stationary[stopped].all()
    slow = (v > 0.1).sum(axis=1) > 400  # yielding at 0.2 m/s or faster for over 2 s: 0.4 m
    assert not stationary[slow].any()
    assert default.partial.counts["stationary"] == int(stationary[~rev].sum())


def test_tags_and_split_come_from_the_registry_and_the_episode(labelled):
    for ep in labelled:
        s, row = ep["result"].samples, ep["row"]
        ds = DATASETS[row["dataset"]]
        assert set(s.column("dataset_id").to_pylist()) == {ds.id}
        assert set(s.column("embodiment_id").to_pylist()) == {EMBODIMENTS[ds.embodiment].id}
        assert set(s.column("robot_instance").to_pylist()) == {row["robot_instance"]}
        assert set(s.column("split").to_pylist()) == {row["split"]}
        assert s.column("anchor_id").null_count == s.num_rows
    assert {ep["row"]["split"] for ep in labelled} >= {"train", "test"}
