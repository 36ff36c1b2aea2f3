"""x+ stops at the hand-back: on generated fleet logs with takeovers of 1–6 s, against the
generator's ground truth (its interventions' end_ns and true poses), no x+ waypoint after the
hand-back is unmasked, those before it are unmasked and are the true executed motion, and pairs
whose human segment is shorter than ``min_human_s`` are skipped and counted (``human_short``)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.preferences.stage import PreferenceConfig, extract_preferences
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, plan_logs, run_job
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.atomic import write_json_atomic

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
LOG_S = 90.0  # room for about five takeovers per log
TAKEOVER_S = (1.0, 6.0)
WAYPOINT_OFFSETS_NS = 200_000_000 * np.arange(1, 21)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[dict]:
    """Two fleet logs (small video) with 1–6 s takeovers, ingested, with their truth."""
    out = tmp_path_factory.mktemp("handback")
    jobs = plan_logs(SampleDataConfig(out=out, seed=5, width=160, height=90, datasets=("fleet",)))
    got = []
    for job in jobs:
        job = replace(job, spec=replace(job.spec, duration_s=LOG_S, intervention_s=TAKEOVER_S))
        run_job(str(out), job, jpeg_quality=80)
        cal = out / "calibration" / f"{job.spec.robot_instance}.json"
        write_json_atomic(job.calibration, cal)
        ref = SourceRef(out / job.path, job.path, "fleet", job.spec.robot_instance, cal)
        res = ingest_log(ref, DATASETS, EMBODIMENTS)
        assert res.episodes.num_rows == 1
        name = job.spec.name
        got.append(
            {
                "ref": ref,
                "episodes": res.episodes.to_pylist(),
                "timelines": res.timelines,
                "truth": json.loads((out / "truth" / f"{name}.json").read_text())["interventions"],
                "poses": load_true_poses(out / "truth" / f"{name}.poses.parquet"),
            }
        )
    return got


def _extract(log: dict, cfg: PreferenceConfig):
    return extract_preferences(
        log["ref"].path, DATASETS["fleet"], log["episodes"], log["timelines"], None, None, None, cfg
    )


def _true_traj(poses, t_ns: int) -> np.ndarray:
    """The true executed motion at t+0.2 … t+4.0 s in the true robot frame at t; (20, 3)."""
    x0, y0, q0 = (v[0] for v in poses.at(np.array([t_ns])))
    x, y, yaw = poses.at(t_ns + WAYPOINT_OFFSETS_NS)
    c, s = np.cos(q0), np.sin(q0)
    return np.stack([c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0), yaw - q0], axis=1)


def _candidates(log: dict, result) -> list[tuple[dict, dict, int]]:
    """Per detected intervention: (its row, the truth's, the time of its start tick)."""
    ivs = result.interventions.to_pylist()
    assert len(ivs) == len(log["truth"])
    t = log["timelines"][log["episodes"][0]["episode_id"]].column("t_ns").to_numpy()
    return [(iv, tr, int(t[np.searchsorted(t, iv["start_ns"])])) for iv, tr in zip(ivs, log["truth"])]


@pytest.mark.parametrize("min_human_s", [1.0, 2.0])
def test_x_plus_is_masked_at_the_true_hand_back(logs, min_human_s):
    cfg = PreferenceConfig(min_human_s=min_human_s)
    n_pairs = n_short = n_masked = 0
    for log in logs:
        result = _extract(log, cfg)
        by_tick = {row["t_ns"]: row for row in result.pairs.to_pylist()}
        sure_short = maybe_short = 0
        for iv, truth, t in _candidates(log, result):
            human_ns = truth["end_ns"] - t  # the true human segment from the pair's tick
            # The stage's hand-back is the detected end at its earliest: up to 2 error bounds early.
            slack_ns = 2 * iv["end_err_ns"]
            sure_short += human_ns < cfg.min_human_ns
            maybe_short += human_ns < cfg.min_human_ns + slack_ns
            row = by_tick.get(t)
            if row is None:
                continue
            assert human_ns >= cfg.min_human_ns  # a pair's human segment is never too short
            at_ns = t + WAYPOINT_OFFSETS_NS
            valid = np.array(row["x_plus_valid"])
            assert not np.any(valid & (at_ns > truth["end_ns"]))  # nothing after the hand-back is unmasked
            assert np.all(valid[at_ns <= truth["end_ns"] - slack_ns])  # everything clearly before it is
            assert np.array_equal(valid, np.arange(20) < valid.sum())  # one leading run
            x_plus = np.array(row["x_plus_m"]).reshape(20, 3)
            assert np.abs(x_plus[valid] - _true_traj(log["poses"], t)[valid]).max() < 0.01
            assert not x_plus[~valid].any()
            n_masked += int((~valid).sum())
        assert sure_short <= result.skipped["human_short"] <= maybe_short
        assert result.pairs.num_rows + sum(result.skipped.values()) == result.interventions.num_rows
        n_pairs += result.pairs.num_rows
        n_short += result.skipped["human_short"]
    # The logs hold takeovers shorter than 2 s, between 2 and 4 s (partly masked) and longer than x+.
    durations_s = np.array([(tr["end_ns"] - tr["start_ns"]) * 1e-9 for log in logs for tr in log["truth"]])
    assert durations_s.min() < 2.0 and np.any((durations_s > 2.2) & (durations_s < 4.0)) and durations_s.max() > 4.0
    assert n_pairs >= 5 and n_masked > 0
    assert (n_short > 0) == (min_human_s > durations_s.min() + 0.1)
