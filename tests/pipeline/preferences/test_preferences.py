"""Preference pairs on the sample fleet logs, against the generator's ground truth: interventions,
the debounced glitch, x+ / x- geometry, every skip reason, outputs (Parquet, WebDataset) and stats."""

from __future__ import annotations

import io
import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch
import webdataset as wds

from fleetdata.loaders.preferences import PreferencePairs
from fleetdata.pipeline.preferences.read import read_log_streams
from fleetdata.pipeline.preferences.stage import (
    SKIP_REASONS,
    PreferenceConfig,
    extract_preferences,
    frames_reader,
    preferences_from_streams,
    write_preferences,
)
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH, INTERVENTIONS
from fleetdata.schemas.trajectory import normalize_traj
from fleetdata.schemas.validate import validate_parquet
from tests.fleet_logs import FLEET, Log, ingest_fleet_logs, tick_jpeg, write_frames

TICK_NS = 50_000_000
MAX_AGE_NS = PreferenceConfig().max_plan_age_ns


@pytest.fixture(scope="module")
def fleet(sample_dir: Path, tmp_path_factory) -> tuple[list[Log], Path]:
    """The sample's fleet logs ingested, and a frames folder with every tick's (synthetic) frame."""
    frames_dir = tmp_path_factory.mktemp("frames")
    logs = ingest_fleet_logs(sample_dir, frames_dir)
    assert len(logs) == 2 and all(log.truth["interventions"] for log in logs)
    return logs, frames_dir


def _extract(log: Log, frames_dir: Path | None, cfg: PreferenceConfig = PreferenceConfig(), **kw):
    return extract_preferences(
        log.ref.path,
        FLEET,
        kw.get("episodes", log.episodes),
        kw.get("timelines", log.timelines),
        frames_dir,
        kw.get("anchors"),
        kw.get("scale_m"),
        cfg,
    )


def _truth_traj(log: Log, t_ns: int, x, y, yaw) -> np.ndarray:
    """Poses (odom) in the true robot frame at t."""
    x0, y0, q0 = (v[0] for v in log.poses.at(np.array([t_ns])))
    c, s = np.cos(q0), np.sin(q0)
    return np.stack([c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0), yaw - q0], axis=1)


def test_interventions_found_within_a_tick_and_glitch_debounced(fleet):
    logs, frames_dir = fleet
    for log in logs:
        result = _extract(log, frames_dir)
        assert result.problems.num_rows == 0
        ivs = result.interventions.to_pylist()
        truth = log.truth["interventions"]
        assert len(ivs) == len(truth)
        for iv, tr in zip(ivs, truth):
            assert abs(iv["start_ns"] - tr["start_ns"]) <= TICK_NS and abs(iv["end_ns"] - tr["end_ns"]) <= TICK_NS
            assert abs(iv["start_ns"] - tr["start_ns"]) <= iv["start_err_ns"]
            assert abs(iv["end_ns"] - tr["end_ns"]) <= iv["end_err_ns"]
            assert iv["duration_s"] == pytest.approx((tr["end_ns"] - tr["start_ns"]) * 1e-9, abs=0.1)
            assert not iv["open_start"] and not iv["open_end"] and iv["n_pairs"] == 1
            assert iv["episode_id"] == log.episodes[0]["episode_id"] and iv["robot_instance"] == log.ref.robot_instance
        # The glitch lies in no intervention; without debouncing it becomes one.
        assert log.truth["control_blips_ns"]
        for blip in log.truth["control_blips_ns"]:
            assert not any(iv["start_ns"] - 1e9 <= blip <= iv["end_ns"] + 1e9 for iv in ivs)
        raw = _extract(log, None, PreferenceConfig(min_switch_s=0.0)).interventions.to_pylist()
        assert len(raw) == len(truth) + len(log.truth["control_blips_ns"])


def test_pairs_match_ground_truth_within_a_centimetre(fleet):
    logs, frames_dir = fleet
    for log in logs:
        cfg = PreferenceConfig(pair_offsets_ticks=(0, 3, 6))
        result = _extract(log, frames_dir, cfg)
        assert result.pairs.num_rows >= 2
        stamps = np.unique(log.plans.column("stamp_ns").to_numpy())
        true_start = log.truth["interventions"][0]["start_ns"]
        for row in result.pairs.to_pylist():
            t = row["t_ns"]
            assert t >= true_start - TICK_NS
            ts = t + np.arange(1, 21) * 200_000_000
            # x+: the true poses up to the hand-back, 0 after it.
            x_plus = _truth_traj(log, t, *log.poses.at(ts))
            valid = np.array(row["x_plus_valid"])
            got = np.array(row["x_plus_m"]).reshape(20, 3)
            assert np.abs(got[valid] - x_plus[valid]).max() < 0.01 and not got[~valid].any()
            assert valid[0] and not np.all(valid)  # the sample's takeovers are shorter than 4 s
            # x-: the truth's last plan before the takeover, interpolated at t+0.2k, in the true frame at t.
            stamp = t - row["plan_age_ns"]
            assert stamp == stamps[stamps <= true_start].max()
            plan = log.plans.filter(pc.equal(log.plans.column("stamp_ns"), stamp))
            rel_s = (plan.column("t_ns").to_numpy() - t) * 1e-9
            x, y, yaw = (
                np.interp((ts - t) * 1e-9, rel_s, plan.column(c).to_numpy()) for c in ("x_m", "y_m", "yaw_rad")
            )
            x_minus = _truth_traj(log, t, x, y, yaw)
            assert np.abs(np.array(row["x_minus_m"]).reshape(20, 3) - x_minus).max() < 0.01
            assert 0 <= row["plan_age_ns"] <= MAX_AGE_NS
            # Context: the frames of ticks t-10..t, in order.
            ticks = [
                int(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR)[64, 176, 2])
                for j in row["context_frames"]
            ]
            assert np.allclose(ticks, [(k * 7) % 256 for k in range(row["tick"] - 10, row["tick"] + 1)], atol=3)
            assert row["robot_instance"] == log.ref.robot_instance and row["dataset_id"] == FLEET.id
            assert row["pair_id"] == f"{row['episode_id']}_{row['intervention_index']:03d}_{row['tick']:06d}"


def _expected_stale(log: Log, result, offsets) -> int:
    """Offsets whose tick (inside the intervention) sees the plan older than the limit."""
    iv = result.interventions.to_pylist()[0]
    tl = log.timelines[iv["episode_id"]]
    t = tl.column("t_ns").to_numpy()
    start_tick = int(np.searchsorted(t, iv["start_ns"]))
    return sum(
        1 for k in offsets if t[start_tick + k] < iv["end_ns"] and t[start_tick + k] - iv["plan_stamp_ns"] > MAX_AGE_NS
    )


def test_skipped_pairs_are_counted_by_reason(fleet, tmp_path: Path):
    logs, frames_dir = fleet
    log = logs[0]
    ep_id = log.episodes[0]["episode_id"]
    base = _extract(log, frames_dir)
    assert set(base.skipped) == set(SKIP_REASONS) and sum(base.skipped.values()) == 0
    start_tick = base.pairs.column("tick")[0].as_py()

    offsets = (0, 4, 8, 12, 16, 40)
    stale = _extract(log, frames_dir, PreferenceConfig(pair_offsets_ticks=offsets))
    assert stale.skipped["stale_plan"] == _expected_stale(log, stale, offsets) > 0
    assert stale.pairs.num_rows + stale.skipped["stale_plan"] == len(offsets)

    assert _extract(log, frames_dir, PreferenceConfig(min_ade_m=1e3)).skipped["similar"] == 1
    assert _extract(log, frames_dir, PreferenceConfig(odom_frame="map")).skipped["plan_frame"] == 1
    # The sample's takeovers last 2–4 s: a 10 s minimum human segment leaves none.
    assert _extract(log, frames_dir, PreferenceConfig(min_human_s=10.0)).skipped["human_short"] == 1

    # The episode ends 2 s after the takeover: the horizon is cut.
    cut = log.timelines[ep_id].slice(0, start_tick + 40)
    got = _extract(log, frames_dir, timelines={ep_id: cut})
    assert got.skipped["horizon_cut"] == 1 and got.pairs.num_rows == 0

    # The episode starts after the takeover: no episode holds it.
    late = log.timelines[ep_id].slice(start_tick + 20)
    late = late.set_column(late.schema.get_field_index("tick"), "tick", pa.array(np.arange(late.num_rows), pa.int32()))
    got = _extract(log, frames_dir, timelines={ep_id: late})
    assert got.skipped["outside_episode"] == 1 and got.interventions.column("episode_id").null_count == 1

    # A context frame is missing (and, separately, the timeline marks a context tick invalid).
    holes = tmp_path / "holes"
    ticks = np.arange(log.timelines[ep_id].num_rows)
    write_frames(holes, ep_id, ticks[ticks != start_tick - 3])
    assert _extract(log, holes).skipped["context_missing"] == 1
    valid = log.timelines[ep_id].column("valid").to_numpy().copy()
    valid[start_tick - 5] = False
    invalid = log.timelines[ep_id].set_column(
        log.timelines[ep_id].schema.get_field_index("valid"), "valid", pa.array(valid)
    )
    assert _extract(log, None, timelines={ep_id: invalid}).skipped["context_missing"] == 1

    # No plan before the takeover; a plan that does not reach t+4 s.
    streams = read_log_streams(log.ref.path, FLEET, log.ref.source, MAX_AGE_NS)
    no_plan = replace(streams, plan_stamp_ns=np.zeros(0, np.int64), plans={})
    got = preferences_from_streams(no_plan, log.ref.source, "fleet", log.episodes, log.timelines, None, None, None)
    assert got.skipped["no_plan"] == 1 and got.interventions.column("plan_stamp_ns").null_count == 1
    short = {
        s: replace(p, t_ns=p.t_ns[:30], x_m=p.x_m[:30], y_m=p.y_m[:30], yaw_rad=p.yaw_rad[:30])
        for s, p in streams.plans.items()
    }
    got = preferences_from_streams(
        replace(streams, plans=short), log.ref.source, "fleet", log.episodes, log.timelines, None, None, None
    )
    assert got.skipped["plan_short"] == 1


def test_anchor_ids_are_the_nearest_anchors(fleet):
    logs, frames_dir = fleet
    base = _extract(logs[1], frames_dir)
    x_plus = np.array(base.pairs.column("x_plus_m")[0].as_py()).reshape(20, 3)
    x_minus = np.array(base.pairs.column("x_minus_m")[0].as_py()).reshape(20, 3)
    scale = 5.0
    anchors = np.stack([np.zeros((20, 3)), normalize_traj(x_minus, scale), normalize_traj(x_plus, scale)])
    got = _extract(logs[1], frames_dir, anchors=anchors, scale_m=scale)
    assert got.pairs.column("h_plus").to_pylist() == [2] and got.pairs.column("h_minus").to_pylist() == [1]
    assert base.pairs.column("h_plus").to_pylist() == [-1]
    with pytest.raises(ValueError, match="scale_m"):
        _extract(logs[1], frames_dir, anchors=anchors)


def test_outputs_validate_are_deterministic_and_readable(fleet, tmp_path: Path):
    logs, frames_dir = fleet
    cfg = PreferenceConfig(pair_offsets_ticks=(0, 2, 4))
    for out in (tmp_path / "a", tmp_path / "b"):
        for log in logs:
            files = write_preferences(_extract(log, frames_dir, cfg), out)
            assert {f.kind for f in files} == {"preference_pairs", "wds", "interventions", "quarantine", "json"}
    a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert a == sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert all((tmp_path / "a" / p).read_bytes() == (tmp_path / "b" / p).read_bytes() for p in a)
    assert not list((tmp_path / "a").rglob("*.tmp"))

    out = tmp_path / "a"
    pairs = pa.concat_tables([pq.read_table(p) for p in sorted((out / "pairs").glob("*.parquet"))])
    assert sum(validate_parquet(p, "preference_pairs") for p in (out / "pairs").glob("*.parquet")) == pairs.num_rows
    assert pairs.num_rows >= 4
    for p in (out / "interventions").glob("*.parquet"):
        assert pq.read_schema(p).equals(INTERVENTIONS, check_metadata=False)

    # WebDataset: every pair once, one sample per key, the same arrays and frames as the Parquet rows.
    by_id = {r["pair_id"]: r for r in pairs.to_pylist()}
    seen = []
    for s in wds.WebDataset(sorted(str(p) for p in (out / "wds").glob("*.tar")), shardshuffle=False):
        row = by_id[s["__key__"]]
        meta = json.loads(s["json"])
        assert meta["tick"] == row["tick"] and meta["n_frames"] == 11 and meta["h_plus"] == row["h_plus"]
        for name in ("x_plus_m", "x_minus_m"):
            arr = np.load(io.BytesIO(s[f"{name}.npy"]))
            assert arr.dtype == np.float32 and np.array_equal(arr.reshape(-1), np.float32(row[name]))
        mask = np.load(io.BytesIO(s["x_plus_valid.npy"]))
        assert mask.dtype == bool and mask.tolist() == row["x_plus_valid"]
        assert [s[f"frame{i:04d}.jpg"] for i in range(11)] == row["context_frames"]
        seen.append(s["__key__"])
    assert sorted(seen) == sorted(by_id)

    # The loader reads them back.
    ds = PreferencePairs(out)
    assert len(ds) == pairs.num_rows
    sample = ds[0]
    assert sample.obs.shape == (11, 3, IMAGE_HEIGHT, IMAGE_WIDTH) and sample.obs.dtype == torch.uint8
    assert np.allclose(sample.x_plus.numpy().reshape(-1), pairs.column("x_plus_m")[0].as_py())
    assert sample.x_plus_valid.dtype == torch.bool
    assert sample.x_plus_valid.tolist() == pairs.column("x_plus_valid")[0].as_py()

    # Every takeover of the truth, once, with its duration.
    table = pa.concat_tables(pq.read_table(p) for p in sorted((out / "interventions").glob("*.parquet")))
    takeovers = table.filter(pc.invert(table.column("open_start")))
    assert sorted(takeovers.column("robot_instance").to_pylist()) == ["fleet-017", "fleet-042"]
    durations = [(iv["end_ns"] - iv["start_ns"]) * 1e-9 for log in logs for iv in log.truth["interventions"]]
    assert sum(takeovers.column("duration_s").to_pylist()) == pytest.approx(sum(durations), abs=0.2)


def test_bad_logs_give_problems_not_exceptions(fleet, sample_dir: Path, tmp_path: Path):
    logs, _ = fleet
    log = logs[0]
    bag = sample_dir / "scand/jackal_000.bag"
    got = read_log_streams(bag, FLEET, "scand/jackal_000.bag", MAX_AGE_NS)
    assert [p.reason for p in got.problems] == ["missing_topic"] and "control_mode" in got.problems[0].detail
    broken = tmp_path / log.name
    shutil.copytree(log.ref.path, broken)
    mcap = next(broken.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    result = extract_preferences(broken, FLEET, log.episodes, log.timelines, None, None, None)
    reasons = result.problems.column("reason").to_pylist()
    assert reasons == ["unreadable"] and result.problems.column("stage").to_pylist() == ["preferences"]
    assert log.ref.source in result.problems.column("detail")[0].as_py()
    empty = extract_preferences(log.ref.path, FLEET, [], {}, None, None, None)
    assert empty.pairs.num_rows == 0 and empty.interventions.num_rows == 0


def test_frames_reader_reads_only_what_is_asked(fleet):
    logs, frames_dir = fleet
    ep_id = logs[0].episodes[0]["episode_id"]
    got = frames_reader(frames_dir)(ep_id, np.array([5, 6, 7, 100000]))
    assert sorted(got) == [5, 6, 7] and got[6] == tick_jpeg(6)
    assert frames_reader(frames_dir)("nope", np.array([1])) == {}
