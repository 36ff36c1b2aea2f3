"""Deployment metrics (IR, NIR): hand-computed cases on tiny synthetic timelines, and a real build of
the sample fleet logs against the generator's ground truth (true poses, takeover intervals)."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.preferences.read import read_log_streams
from fleetdata.pipeline.report import data as rd
from fleetdata.pipeline.report.deployment import deployment_metrics, deployment_table
from fleetdata.pipeline.sample_data.trajectory import TruePoses
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.schemas.interventions import MIN_TAKEOVER_S, TAKEOVER
from fleetdata.schemas.registry import load_datasets
from fleetdata.schemas.tables import TICK_NS

DATASETS = load_datasets()
DAY_NS = 86_400 * 10**9
D1 = int(datetime(2026, 5, 28, tzinfo=UTC).timestamp()) * 10**9  # midnight UTC
A, M, U = 0, 1, -1  # control modes: autonomous, manual, unknown


# --- hand-computed cases -------------------------------------------------------------------------


def _write_build(root: Path, episodes: list[dict]) -> Path:
    """A build folder with episodes.parquet and one timeline file per episode (the columns the
    metrics read). Each episode: id, robot, t_start_ns, step_m (straight line along x), mode (per
    tick), has_control_mode; tick 3 is invalid (no frame) in every episode."""
    (root / "timeline").mkdir(parents=True)
    fleet = DATASETS["fleet"].id
    rows = [
        {
            "episode_id": e["id"],
            "dataset_id": fleet,
            "robot_instance": e["robot"],
            "source": f"fleet/{e['robot']}/{e['id']}",
            "segment_index": 0,
            "has_control_mode": e["has_control_mode"],
        }
        for e in episodes
    ]
    schema = pa.schema(
        [
            ("episode_id", pa.string()),
            ("dataset_id", pa.int16()),
            ("robot_instance", pa.string()),
            ("source", pa.string()),
            ("segment_index", pa.int32()),
            ("has_control_mode", pa.bool_()),
        ]
    )
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), root / "episodes.parquet")
    for e in episodes:
        n = len(e["mode"])
        tick = np.arange(n)
        table = pa.table(
            {
                "episode_id": [e["id"]] * n,
                "tick": pa.array(tick, pa.int32()),
                "t_ns": pa.array(e["t_start_ns"] + tick * TICK_NS, pa.int64()),
                "x_m": tick * e["step_m"],
                "y_m": np.zeros(n),
                "control_mode": pa.array(e["mode"], pa.int8()),
                "valid": tick != 3,
            }
        )
        pq.write_table(table, root / "timeline" / f"{e['id']}.parquet")
    return root


def _modes(n: int, *runs: tuple[int, int, int]) -> list[int]:
    mode = [A] * n
    for start, end, m in runs:
        mode[start:end] = [m] * (end - start)
    return mode


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    """Robot r1: episode e1 at 1 m/s (0.05 m per tick), 200 ticks on day D1: manual at start
    (ticks 0-9), a glitch (50-51), a 2 s takeover (100-139), unknown mode at the end (190-199);
    episode e3 at 2 m/s, 200 ticks across midnight D1 -> D2 (tick 100 is midnight), a 1 s
    takeover at ticks 60-79. Robot r2: episode e2 without control mode."""
    return _write_build(
        tmp_path,
        [
            {
                "id": "e1",
                "robot": "r1",
                "t_start_ns": D1 + 600 * 10**9,
                "step_m": 0.05,
                "mode": _modes(200, (0, 10, M), (50, 52, M), (100, 140, M), (190, 200, U)),
                "has_control_mode": True,
            },
            {
                "id": "e2",
                "robot": "r2",
                "t_start_ns": D1 + 900 * 10**9,
                "step_m": 0.05,
                "mode": _modes(200, (100, 140, M)),
                "has_control_mode": False,
            },
            {
                "id": "e3",
                "robot": "r1",
                "t_start_ns": D1 + DAY_NS - 100 * TICK_NS,
                "step_m": 0.1,
                "mode": _modes(200, (60, 80, M)),
                "has_control_mode": True,
            },
        ],
    )


def test_hand_computed_rates(tiny: Path):
    m = deployment_metrics(tiny)
    # e1: cells 0.05 m, the first and last 0.025 m; unknown ticks 190-199 leave the basis:
    # 9.95 - (9 * 0.05 + 0.025) = 9.475 m. Manual: at start 0.025 + 9 * 0.05 = 0.475 m, takeover
    # 40 * 0.05 = 2 m (tick 3, invalid, still counts); the glitch is autonomous distance.
    # e3: 0.05 + 198 * 0.1 + 0.05 = 19.9 m, takeover 20 * 0.1 = 2 m.
    distance_m, manual_m = 9.475 + 19.9, 0.475 + 2.0 + 2.0
    (r1,) = m["by_robot"]  # r2 has no control mode: not counted
    for row in (r1, m["overall"]):
        assert row["episodes"] == 2 and row["interventions"] == 2 and row["glitches"] == 1
        assert row["distance_km"] == pytest.approx(distance_m / 1000, rel=1e-12)
        assert row["IR"] == pytest.approx(manual_m / distance_m, rel=1e-12)  # 0.15234...
        assert row["NIR"] == pytest.approx(2 / (distance_m / 1000), rel=1e-12)  # 68.09 per km
        assert row["manual_s"] == pytest.approx(3.0) and row["mean_duration_s"] == pytest.approx(1.5)
        assert row["at_start_km"] == pytest.approx(0.475e-3) and row["unknown_km"] == pytest.approx(0.475e-3)
        assert row["hours"] == pytest.approx(390 / 20 / 3600)
    # Days: e1 and e3's first 100 ticks (0.05 + 99 * 0.1 = 9.95 m, its takeover) on D1, the rest on D2.
    d1, d2 = m["by_day"]
    assert (d1["day"], d2["day"]) == ("2026-05-28", "2026-05-29")
    assert d1["distance_km"] == pytest.approx((9.475 + 9.95) / 1000) and d2["distance_km"] == pytest.approx(9.95e-3)
    assert d1["IR"] == pytest.approx(manual_m / (9.475 + 9.95)) and d2["IR"] == 0.0
    assert (d1["interventions"], d2["interventions"], d2["NIR"]) == (2, 0, 0.0)
    seg = {r["episode_id"]: r for r in m["by_segment"]}
    assert set(seg) == {"e1", "e3"}
    assert seg["e1"]["IR"] == pytest.approx(2.475 / 9.475) and seg["e1"]["NIR"] == pytest.approx(1 / 9.475e-3)
    assert seg["e3"]["IR"] == pytest.approx(2.0 / 19.9) and seg["e3"]["mean_duration_s"] == pytest.approx(1.0)
    json.dumps(m, allow_nan=False)
    text = deployment_table(m)
    assert "by robot" in text and "2026-05-29" in text and "e3" in text


def test_min_takeover_s_turns_short_takeovers_into_glitches(tiny: Path):
    # 1.5 s: e3's 1 s takeover becomes a glitch: autonomous distance, no event.
    row = deployment_metrics(tiny, min_takeover_s=1.5)["overall"]
    assert row["interventions"] == 1 and row["glitches"] == 2 and row["manual_s"] == pytest.approx(2.0)
    assert row["IR"] == pytest.approx(2.475 / 29.375) and row["NIR"] == pytest.approx(1 / 29.375e-3)


def test_a_build_without_control_mode_has_no_rates(tmp_path: Path):
    root = _write_build(
        tmp_path,
        [{"id": "e", "robot": "r", "t_start_ns": D1, "step_m": 0.05, "mode": [U] * 100, "has_control_mode": False}],
    )
    m = deployment_metrics(root)
    assert m["by_robot"] == m["by_day"] == m["by_segment"] == []
    assert m["overall"]["distance_km"] == 0 and m["overall"]["IR"] is None and m["overall"]["NIR"] is None
    with pytest.raises(FileNotFoundError):
        deployment_metrics(tmp_path / "nothing")


# --- the sample fleet logs against the generator's ground truth --------------------------------------


@pytest.fixture(scope="module")
def fleet_build(tiny_build) -> Path:
    """A real build (to the episodes: all the metrics read) of the sample's fleet logs."""
    _, out, report = tiny_build("deployment", only=["fleet"], processes=False, until="episodes")
    assert not report.failed
    return out


def _true_path_m(poses: TruePoses, a_ns: int, z_ns: int) -> float:
    """Exact true path length over [a_ns, z_ns]: the robot moves at |v_mps| of each command-grid
    sample until the next one."""
    t = poses.t_ns
    overlap_ns = np.clip(t + poses.dt_ns, a_ns, z_ns) - np.clip(t, a_ns, z_ns)
    return float(np.abs(poses.v_mps) @ overlap_ns * 1e-9)


def _truth(sample_dir: Path, build: Path) -> dict[str, dict]:
    """Per robot from the generator's truth over each episode's span [first tick, last tick]: the
    true path length (distance_m), the true path length under takeover (manual_m, two ways, below),
    and the takeovers begun in the span as (start_ns, end_ns, recorded_ns).

    Under takeover, ``manual_m["command"]``: during each truth intervention [start_ns, end_ns) of
    the human's commands. ``manual_m["recorded"]``: during the same intervention as the log's
    control-mode topic records it, from its first message at or after start_ns (recorded_ns) to
    its first message at or after end_ns; the topic is the only record of who drives, and it is
    periodic (10 Hz), so no metric on the data can place a switch closer than its period."""
    episodes = pq.read_table(build / "episodes.parquet").to_pylist()
    out: dict[str, dict] = {}
    for e in (e for e in episodes if e["has_control_mode"]):
        name = Path(e["source"]).name
        meta = json.loads((sample_dir / "truth" / f"{name}.json").read_text())
        poses = load_true_poses(sample_dir / "truth" / f"{name}.poses.parquet")
        control = read_log_streams(sample_dir / e["source"], DATASETS["fleet"], e["source"], 0).control_stamp_ns
        a, z = e["t_start_ns"], e["t_start_ns"] + (e["n_ticks"] - 1) * TICK_NS
        empty = {"distance_m": 0.0, "manual_m": {"command": 0.0, "recorded": 0.0}, "events": []}
        robot = out.setdefault(e["robot_instance"], empty)
        robot["distance_m"] += _true_path_m(poses, a, z)
        for iv in meta["interventions"]:
            s, t = (int(control[np.searchsorted(control, v)]) for v in (iv["start_ns"], iv["end_ns"]))
            robot["manual_m"]["command"] += _true_path_m(poses, max(a, iv["start_ns"]), min(z, iv["end_ns"]))
            robot["manual_m"]["recorded"] += _true_path_m(poses, max(a, s), min(z, t))
            if a <= iv["start_ns"] <= z:
                robot["events"].append((iv["start_ns"], iv["end_ns"], s))
    return out


@pytest.mark.parametrize("window", ["command", "recorded"])
def test_ir_and_nir_agree_with_the_generator_truth_within_one_percent(sample_dir: Path, fleet_build: Path, window):
    truth = _truth(sample_dir, fleet_build)
    m = deployment_metrics(fleet_build)
    got = {r["robot_instance"]: r for r in m["by_robot"]}
    assert set(got) == set(truth) == {"fleet-017", "fleet-042"}
    distance_m = manual_m = events = 0
    for robot, t in truth.items():
        ir, nir = t["manual_m"][window] / t["distance_m"], len(t["events"]) / (t["distance_m"] / 1000)
        assert got[robot]["interventions"] == len(t["events"]) > 0
        assert got[robot]["IR"] == pytest.approx(ir, rel=0.01)
        assert got[robot]["NIR"] == pytest.approx(nir, rel=0.01)
        distance_m, manual_m, events = (
            distance_m + t["distance_m"],
            manual_m + t["manual_m"][window],
            events + len(t["events"]),
        )
    overall = m["overall"]
    assert overall["interventions"] == events
    assert overall["IR"] == pytest.approx(manual_m / distance_m, rel=0.01)
    assert overall["NIR"] == pytest.approx(events / (distance_m / 1000), rel=0.01)


def test_each_takeover_run_is_a_true_intervention_seen_by_the_control_topic(sample_dir: Path, fleet_build: Path):
    """Event for event: every takeover run starts at the first tick at or after the control message
    that reports the truth intervention (which is at most one 10 Hz period after it), and lasts
    the intervention's duration within a control period and a tick."""
    truth = _truth(sample_dir, fleet_build)
    episodes = rd.collect(rd.scan(fleet_build, rd.EPISODES))
    spans = rd.intervention_spans(fleet_build, episodes, MIN_TAKEOVER_S).filter(kind=TAKEOVER)
    t_start = dict(zip(episodes["episode_id"], episodes["t_start_ns"]))
    for robot, t in truth.items():
        runs = [
            (t_start[r["episode_id"]] + r["start_tick"] * TICK_NS, r["duration_s"])
            for r in spans.filter(robot_instance=robot).to_dicts()
        ]
        assert len(runs) == len(t["events"])
        for (first_ns, duration_s), (start, end, recorded) in zip(sorted(runs), sorted(t["events"])):
            assert 0 <= recorded - start < 100_000_000 and 0 <= first_ns - recorded < TICK_NS
            assert abs(duration_s - (end - start) / 1e9) < 0.1 + 0.05


def test_the_cli_prints_ir_and_nir_per_robot_and_overall(fleet_build: Path, capsys):
    from fleetdata.cli import main

    assert main(["interventions", str(fleet_build), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert {"IR", "NIR"} <= set(metrics["overall"]) and all({"IR", "NIR"} <= set(r) for r in metrics["by_robot"])
    assert main(["interventions", str(fleet_build)]) == 0
    assert "NIR" in capsys.readouterr().out
