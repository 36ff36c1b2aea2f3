"""GPS goals on a long log whose wheel odometry drifts (the generator's ``fleet_long`` segment:
6.5 min, 2 % speed and 3 % yaw-rate scale error, 0.11 deg/s heading drift, 2.5 Hz GPS with 1 m
RMS error), checked against the generator's true poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.dags.stages import ingest_task, labels_task
from fleetdata.dags.tasks import TaskResult
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.labels.stage import LabelConfig, label_episode
from fleetdata.pipeline.sample_data.generate import LONG_ROBOT, SampleDataConfig, generate
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.schemas.registry import load_datasets, load_embodiments, packaged_registry
from fleetdata.schemas.tables import TICK_NS
from tests.builds import source, write_spec


@pytest.fixture(scope="module")
def long_log(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("long")
    generate(SampleDataConfig(out=out, seed=3, width=192, height=108, datasets=("fleet_long",)), progress=False)
    spec = write_spec(tmp_path_factory.mktemp("long-spec"), sources=[source("fleet", out, glob="fleet_long/*/*")])
    (ref,) = resolve_sources(load_spec(spec))
    ingested = ingest_log(ref, load_datasets(), load_embodiments())
    (row,) = ingested.episodes.to_pylist()
    (log,) = json.loads((out / "manifest.json").read_text())["logs"]
    return {
        "ref": ref,
        "row": row,
        "timeline": ingested.timelines[row["episode_id"]],
        "truth": load_true_poses(out / log["truth"]["poses"]),
    }


def _true_goals(long_log: dict, samples, horizon_ticks: int) -> np.ndarray:
    """True goal position in the true robot frame at t: (m, 2)."""
    row, truth = long_log["row"], long_log["truth"]
    tick = samples.column("tick").to_numpy().astype(np.int64)
    g_ns = row["t_start_ns"] + TICK_NS * np.minimum(tick + horizon_ticks, row["n_ticks"] - 1)
    x0, y0, a0 = truth.at(samples.column("t_ns").to_numpy())
    x, y, _ = truth.at(g_ns)
    c, s = np.cos(a0), np.sin(a0)
    return np.stack([c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0)], axis=1)


def test_gps_goals_on_a_long_drifting_log_come_from_local_fits(long_log):
    row = long_log["row"]
    assert row["n_ticks"] >= 6 * 60 * 20 and row["has_gps"] and row["dataset"] == "fleet"
    assert row["robot_instance"] == LONG_ROBOT
    cfg = LabelConfig()
    res = label_episode(row, long_log["timeline"], cfg)
    s = res.samples
    gps = np.array(s.column("goal_source").to_pylist()) == "gps"
    assert gps.mean() >= 0.9 and not res.problems
    goal = s.column("goal_xy_m").combine_chunks().flatten().to_numpy().reshape(-1, 2)
    err = np.hypot(*(goal - _true_goals(long_log, s, int(cfg.goal_horizon_s * 20))).T)
    assert np.median(err[gps]) < 1.5
    rms = s.column("goal_fit_rms_m").to_numpy(zero_copy_only=False)
    assert np.all(np.isfinite(rms[gps])) and np.all(rms[gps] <= cfg.gps_max_rms_m) and np.isnan(rms[~gps]).all()


def test_one_fit_per_episode_cannot_follow_the_drift_and_says_so(long_log):
    """What the local windows fix: a single episode-wide fit leaves metres of residual, so every
    goal falls back to odometry, and the episode is reported ``gps_unusable`` rather than silently."""
    res = label_episode(long_log["row"], long_log["timeline"], LabelConfig(gps_window_s=1e6))
    assert set(res.samples.column("goal_source").to_pylist()) == {"odometry"}
    (problem,) = res.problems
    assert problem.reason == "gps_unusable" and long_log["row"]["episode_id"] in problem.detail


def test_the_labels_task_writes_gps_unusable_as_a_quarantine_row(long_log, tmp_path: Path):
    ref, registry = long_log["ref"], packaged_registry()
    ingested = ingest_task(tmp_path, ref, registry, upstream=[])
    upstream = [TaskResult("k", "ingest", "ingest", True, False, [], ingested.payload)]
    out = labels_task(tmp_path, ref, registry, upstream=upstream, labels={"gps_window_s": 1e6})
    rows = pq.read_table(tmp_path / out.payload["quarantine"]).to_pylist()
    assert [(r["stage"], r["reason"], r["episode_id"]) for r in rows] == [
        ("labels", "gps_unusable", long_log["row"]["episode_id"])
    ]
    assert rows[0]["source"] == ref.source
    local = labels_task(tmp_path, ref, registry, upstream=upstream)  # the default local windows
    assert pq.read_table(tmp_path / local.payload["quarantine"]).num_rows == 0
