"""The scale model of ``fleetdata bench plan`` on hand-made measurements: how its projections move
with workers and hours, the bottleneck, and the CLI with ``--measured`` (no real build is run)."""

from __future__ import annotations

import json

import pytest

from fleetdata.bench.plan import DEFAULT_SECONDS_PER_TASK, USD_PER_WORKER_HOUR, project, stage_graph
from fleetdata.cli import main

PER_SOURCE = ("ingest", "video", "labels", "samples", "preferences")
REDUCTIONS = ("episodes", "normalize", "anchors", "shards", "quarantine", "report")

# One hour of video (72,000 frames at 20 Hz): video dominates the per-source work, shards the reductions.
MEASURED = {
    "stage_task_s": {
        "ingest": 360.0,
        "video": 3600.0,
        "labels": 36.0,
        "samples": 36.0,
        "preferences": 36.0,
        "episodes": 1.0,
        "normalize": 1.0,
        "anchors": 5.0,
        "shards": 60.0,
        "quarantine": 1.0,
        "report": 2.0,
    },
    "data": {"frames_built": 72_000, "logs": 160, "video_minutes": 60.0},
    "build_s": 1000.0,
    "cpu_count": 16,
}


def test_the_graph_is_the_pretrain_products():
    graph = stage_graph()
    assert {s for s, (per_source, _) in graph.items() if per_source} == set(PER_SOURCE)
    assert {s for s, (per_source, _) in graph.items() if not per_source} == set(REDUCTIONS)
    assert graph["samples"][1] == ("labels", "normalize") and graph["preferences"][1] == ("samples", "video", "anchors")


def test_doubling_workers_halves_the_per_source_part_and_leaves_reductions_unchanged():
    few, many = project(MEASURED, workers=32)["stages"], project(MEASURED, workers=64)["stages"]
    for stage in PER_SOURCE:
        assert many[stage]["wall_s"] == pytest.approx(few[stage]["wall_s"] / 2, rel=1e-3)
        assert many[stage]["task_h"] == few[stage]["task_h"]
    for stage in REDUCTIONS:
        assert many[stage]["wall_s"] == few[stage]["wall_s"] == pytest.approx(few[stage]["task_h"] * 3600, rel=1e-3)


def test_the_bottleneck_flips_from_video_to_a_reduction_as_workers_grow():
    few, many = project(MEASURED, workers=8), project(MEASURED, workers=256)
    assert few["bottleneck"] == "video" and many["bottleneck"] == "shards"
    assert "more workers do not shorten" in many["bottleneck_reason"]
    sweep = {row["workers"]: row for row in few["sweep"]}
    assert sweep[8]["bottleneck"] == "video" and sweep[256]["bottleneck"] == "shards"
    # Past the flip doubling the workers no longer halves the wall time, so the cost grows.
    assert sweep[256]["wall_h"] > 0.6 * sweep[128]["wall_h"] and sweep[256]["cost_usd"] > sweep[128]["cost_usd"]
    assert sweep[16]["wall_h"] < 0.6 * sweep[8]["wall_h"]


def test_hours_scale_the_projection_linearly():
    one, two = project(MEASURED, hours=150), project(MEASURED, hours=300)
    assert two["target"]["segments"] == pytest.approx(2 * one["target"]["segments"], abs=1)
    for stage in (*PER_SOURCE, *REDUCTIONS):
        assert two["stages"][stage]["task_h"] == pytest.approx(2 * one["stages"][stage]["task_h"], rel=1e-3)
    assert two["wall_h"] == pytest.approx(2 * one["wall_h"], rel=1e-3)
    assert two["cost_usd"] == pytest.approx(2 * one["cost_usd"], rel=1e-3)


def test_wall_is_the_longer_of_critical_path_and_work_bound_plus_dispatch():
    out = project(MEASURED, workers=64, price=0.1)
    assert out["wall_s"] == pytest.approx(
        max(out["critical_path_s"], out["work_bound_s"]) + out["scheduler_s"], rel=1e-3
    )
    assert out["scheduler_s"] == pytest.approx(out["tasks"] * DEFAULT_SECONDS_PER_TASK, rel=1e-3)
    assert out["tasks"] == 5 * out["target"]["segments"] + 6
    assert out["cost_usd"] == pytest.approx(out["worker_hours"] * 0.1, rel=1e-3)
    assert out["worker_hours"] == pytest.approx(64 * out["wall_h"], rel=1e-3)
    assert out["critical_path"][0] == "ingest" and out["critical_path"][-1] == "report"


def test_scale_and_anchors_measurements_are_used_when_given():
    wrapped = {"e2e": MEASURED, "scale": {"seconds_per_task": 0.01}, "anchors": {"ours_s": {"20000000": 900.0}}}
    out = project(wrapped, hours=300)
    assert out["measured"]["seconds_per_task"] == 0.01 and "bench scale" in out["measured"]["seconds_per_task_from"]
    assert out["stages"]["anchors"]["task_h"] == pytest.approx(900.0 / 3600, rel=1e-3)
    plain = project(MEASURED)
    assert "default" in plain["measured"]["seconds_per_task_from"]


def test_cli_plan_from_a_measured_file_prints_the_documented_keys(tmp_path, capsys):
    path = tmp_path / "all.json"
    path.write_text(json.dumps({"e2e": MEASURED}))
    assert main(["bench", "plan", "--measured", str(path), "--workers", "32", "--hours", "100", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"wall_h", "worker_hours", "cost_usd", "bottleneck", "bottleneck_reason", "stages", "sweep"} <= set(out)
    assert {"critical_path", "measured", "assumptions", "target", "usd_per_worker_hour"} <= set(out)
    assert (
        out["workers"] == 32 and out["target"]["hours"] == 100.0 and out["usd_per_worker_hour"] == USD_PER_WORKER_HOUR
    )
    assert out["measured"]["source"] == str(path) and out["measured"]["frames_built"] == 72_000
    assert set(out["stages"]["video"]) >= {"task_h", "wall_s", "share", "per_source", "scaling"}
    assert [row["workers"] for row in out["sweep"]] == [8, 16, 32, 64, 128, 256]


@pytest.mark.parametrize(
    "content, why",
    [
        ("{not json", "Expecting"),
        (json.dumps({"video": {}}), "stage_task_s"),
        (json.dumps({"stage_task_s": {"video": 1.0}, "data": {"frames_built": 10}}), "ingest"),
        (json.dumps({**MEASURED, "data": {"frames_built": 0}}), "frames_built"),
        (json.dumps({"e2e": MEASURED, "scale": [1]}), "'scale' must be"),
    ],
)
def test_a_bad_measured_file_is_a_clear_error_naming_it(tmp_path, content, why, capsys):
    path = tmp_path / "bad.json"
    path.write_text(content)
    assert main(["bench", "plan", "--measured", str(path), "--json"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("fleetdata: error: ") and "bad.json" in err and why in err and err.count("\n") == 1


def test_a_missing_measured_file_is_a_clear_error(tmp_path, capsys):
    assert main(["bench", "plan", "--measured", str(tmp_path / "absent.json")]) == 1
    assert "absent.json" in capsys.readouterr().err
