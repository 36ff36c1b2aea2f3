"""The scale model of ``fleetdata bench plan`` on hand-made measurements: the fixed/per-hour fit,
the model's structure (per-source, grouped and reduction stages, the schedule, the critical path),
sources of each number, and the CLI (``bench plan --measured``, ``bench e2e --sizes``). No real
build is run and no timing is asserted."""

from __future__ import annotations

import json

import pytest

from fleetdata.bench.e2e import parse_sizes
from fleetdata.bench.plan import (
    DEFAULT_SECONDS_PER_TASK,
    SWEEP_WORKERS,
    USD_PER_WORKER_HOUR,
    Node,
    critical_path,
    fit_line,
    max_load_factor,
    project,
    stage_graph,
)
from fleetdata.cli import build_parser, main
from fleetdata.dags.graph import PRODUCTS, STAGES

# Busy core-seconds per hour of video and fixed seconds per stage: video dominates the per-source
# work, shard groups the grouped work, the report's plots are a fixed cost.
PER_HOUR_S = {
    "ingest": 360.0,
    "episodes": 1.0,
    "video": 3600.0,
    "labels": 36.0,
    "normalize": 1.0,
    "samples": 36.0,
    "anchors": 5.0,
    "shard_groups": 60.0,
    "shards": 0.5,
    "preferences": 36.0,
    "quarantine": 1.0,
    "report": 2.0,
}
# Stages added to the graph later (e.g. report_parts) get a small per-segment cost.
PER_HOUR_S |= {s: 36.0 for s in stage_graph() if s not in PER_HOUR_S}
FIXED_S = {s: 0.5 for s in PER_HOUR_S} | {"report": 20.0, "video": 2.0}


def e2e_run(minutes: float, fixed: dict = FIXED_S, per_hour: dict = PER_HOUR_S, cpus: int = 2) -> dict:
    """What ``bench e2e`` reports for ``minutes`` of 30 s segments with these exact costs."""
    hours = minutes / 60
    tasks = max(2, round(minutes * 2))
    return {
        "stage_task_s": {s: fixed[s] + per_hour[s] * hours for s in per_hour},
        "stage_max_task_s": {s: 1.0 for s in per_hour},
        "stage_tasks": {s: tasks for s in per_hour},
        "data": {"frames_built": round(hours * 72_000), "video_minutes": minutes, "logs": tasks},
        "cpu_count": cpus,
    }


TWO_SIZES = {"sizes_minutes": [1.0, 4.0], "runs": [e2e_run(1.0), e2e_run(4.0)]}

# A small graph: one per-source stage, a grouped stage after it, a serial reduction after that.
TOY = {
    "src": Node("per_source", (), 0),
    "grouped": Node("grouped", ("src",), 1),
    "merge": Node("reduction", ("grouped",), 2),
}


def toy_measured(fixed: float = 0.0) -> dict:
    per_hour = {"src": 3600.0, "grouped": 360.0, "merge": 36.0}
    runs = [e2e_run(m, {s: fixed for s in per_hour}, per_hour) for m in (1.0, 4.0)]
    return {"runs": runs}


def test_the_fit_recovers_known_fixed_and_per_hour_parts():
    fit = fit_line([(0.5, 7.0 + 0.5 * 120.0), (2.0, 7.0 + 2.0 * 120.0)])
    assert fit.fixed_s == pytest.approx(7.0) and fit.per_hour_s == pytest.approx(120.0) and fit.clamped is None
    out = project(TWO_SIZES)
    for stage, row in out["stages"].items():
        assert row["fixed_s"] == pytest.approx(FIXED_S[stage], rel=1e-3, abs=1e-3), stage
        assert row["per_hour_s"] == pytest.approx(PER_HOUR_S[stage], rel=1e-3), stage
        assert row["clamped"] is None and len(row["measured_points_h_s"]) == 2
    assert out["clamped"] == []


def test_negative_parts_are_clamped_to_zero_and_said_so():
    falling = fit_line([(1.0, 10.0), (2.0, 8.0)])
    assert falling.per_hour_s == 0.0 and falling.fixed_s == pytest.approx(9.0) and "per_hour_s" in falling.clamped
    below_zero = fit_line([(1.0, 1.0), (2.0, 5.0)])
    assert below_zero.fixed_s == 0.0 and below_zero.per_hour_s == pytest.approx(11.0 / 5.0)
    assert "fixed_s" in below_zero.clamped
    runs = [e2e_run(1.0), e2e_run(4.0)]
    runs[1]["stage_task_s"]["report"] = runs[0]["stage_task_s"]["report"] - 1.0  # noisy: less at 4x the video
    out = project({"runs": runs})
    assert out["stages"]["report"]["per_hour_s"] == 0.0 and out["stages"]["report"]["clamped"]
    assert any(c.startswith("report: per_hour_s") for c in out["clamped"])


def test_one_size_is_a_line_through_zero_and_the_json_says_fixed_costs_are_unknown():
    fit = fit_line([(0.5, 30.0)])
    assert fit.fixed_s == 0.0 and fit.per_hour_s == pytest.approx(60.0)
    out = project(e2e_run(4.0))
    assert out["stages"]["report"]["source"].startswith("one e2e size")
    assert any("fixed costs unknown" in a for a in out["assumptions"])
    assert not out["goal"]["measured_inputs"]


def test_the_graph_follows_the_stage_definitions():
    graph = stage_graph()
    assert list(graph) == list(PRODUCTS["pretrain"].stages)
    for name, node in graph.items():
        stage = STAGES[name]
        grouped = getattr(stage, "group_count", None) is not None or getattr(stage, "grouped", False)
        assert node.kind == ("grouped" if grouped else "per_source" if stage.per_source else "reduction"), name
        assert all(list(graph).index(d) < list(graph).index(name) for d in node.deps), name
    assert "normalize" in graph["samples"].deps and "anchors" in graph["preferences"].deps
    # The runner waits for a used reduction before it submits any later stage.
    assert all("normalize" in graph[s].deps for s in list(graph)[list(graph).index("samples") :][1:])
    assert graph["video"].priority < min(n.priority for s, n in graph.items() if s != "video")


def test_a_grouped_stage_spreads_over_min_workers_groups_and_a_reduction_is_serial():
    m = toy_measured()
    runs = {n: project(m, workers=n, graph=TOY, groups=64)["stages"] for n in (32, 64, 128)}
    imbalance = max_load_factor(48_508, 64)
    assert runs[64]["grouped"]["tasks"] == 64 and runs[128]["grouped"]["parallel"] == 64
    assert runs[64]["grouped"]["wall_s"] == pytest.approx(360.0 * 300 / 64 * imbalance, rel=1e-3)
    assert runs[32]["grouped"]["wall_s"] == pytest.approx(2 * runs[64]["grouped"]["wall_s"], rel=1e-3)
    assert runs[128]["grouped"]["wall_s"] == pytest.approx(runs[64]["grouped"]["wall_s"], rel=1e-3)
    for n in (32, 64, 128):
        assert runs[n]["merge"]["wall_s"] == runs[n]["merge"]["task_s"] == pytest.approx(36.0 * 300, rel=1e-3)
        assert runs[n]["merge"]["parallel"] == 1
        assert runs[n]["src"]["wall_s"] == pytest.approx(3600.0 * 300 / n, rel=1e-3)
    # Fewer segments than workers: a per-source stage spreads over its segments only.
    small = project(m, hours=0.1, workers=64, graph=TOY)["stages"]["src"]
    assert small["parallel"] == small["tasks"] == 16 and small["wall_s"] == pytest.approx(360.0 / 16, rel=1e-3)


def test_fixed_parts_are_a_per_worker_warm_up_in_distributed_stages():
    plain, warm = project(toy_measured(0.0), hours=1, graph=TOY), project(toy_measured(4.0), hours=1, graph=TOY)
    # The e2e runs had two workers each paying 2 s; each of the 64 workers pays 2 s once.
    assert warm["stages"]["src"]["task_s"] == pytest.approx(plain["stages"]["src"]["task_s"] + 64 * 2.0, rel=1e-4)
    assert warm["stages"]["src"]["wall_s"] == pytest.approx(plain["stages"]["src"]["wall_s"] + 2.0, rel=1e-4)
    assert warm["stages"]["merge"]["task_s"] == pytest.approx(plain["stages"]["merge"]["task_s"] + 4.0, rel=1e-4)


def test_the_schedule_chains_barriers_and_shares_workers_by_priority():
    out = project(toy_measured(), workers=64, graph=TOY)
    st = out["stages"]
    assert st["src"]["start_s"] == 0.0
    assert st["grouped"]["start_s"] == pytest.approx(st["src"]["end_s"], rel=1e-6)
    assert st["merge"]["start_s"] == pytest.approx(st["grouped"]["end_s"], rel=1e-6)
    # A chain: the wall is the sum of the stage walls plus dispatch, and the path is the whole chain.
    assert out["critical_path"] == ["src", "grouped", "merge"]
    assert out["wall_s"] == pytest.approx(sum(st[s]["wall_s"] for s in TOY) + out["scheduler_s"], rel=1e-3)
    assert out["scheduler_s"] == pytest.approx(out["tasks"] * DEFAULT_SECONDS_PER_TASK, rel=1e-3)
    assert out["tasks"] == 48_508 + 64 + 1
    busy = sum(st[s]["task_s"] for s in TOY)
    assert out["utilisation"] == pytest.approx(busy / (64 * out["wall_s"]), rel=1e-3)
    assert out["cost_usd"] == pytest.approx(out["worker_hours"] * USD_PER_WORKER_HOUR, rel=1e-3)
    # Side by side: a serial reduction beside a per-source stage takes one worker from it.
    side = {"src": Node("per_source", (), 0), "merge": Node("reduction", (), 1)}
    out = project({"runs": [e2e_run(m, {"src": 0.0, "merge": 0.0}, {"src": 6300.0, "merge": 1e5}) for m in (1, 4)]},
                  workers=64, graph=side)  # fmt: skip
    st = out["stages"]
    assert st["merge"]["end_s"] == pytest.approx(1e5 * 300, rel=1e-6)
    assert st["src"]["end_s"] == pytest.approx(6300.0 * 300 / 63, rel=1e-4)
    assert out["limited_by"] == "critical path" and out["bottleneck"] == "merge"
    assert "more workers do not shorten" in out["bottleneck_reason"]


def test_critical_path_follows_the_longest_chain():
    graph = {"a": Node("per_source", (), 0), "b": Node("reduction", ("a",), 1), "c": Node("reduction", ("a",), 2)}
    graph["d"] = Node("reduction", ("b", "c"), 3)
    assert critical_path({"a": 1.0, "b": 5.0, "c": 2.0, "d": 1.0}, graph) == (["a", "b", "d"], 7.0)
    assert critical_path({"a": 1.0, "b": 1.0, "c": 2.0, "d": 1.0}, graph) == (["a", "c", "d"], 4.0)


def test_measurements_at_scale_replace_the_per_hour_extrapolation_and_name_their_source():
    scale = {"seconds_per_task": 0.01, "segments": 48_508, "reductions": {"report": 30.0, "nonexistent": 1.0}}
    anchors = {"ours_s": {"20000000": 900.0}, "ours_cpu_s": {"20000000": 1500.0}}
    out = project({"e2e": TWO_SIZES, "scale": scale, "anchors": anchors})
    report, anchor = out["stages"]["report"], out["stages"]["anchors"]
    assert report["task_s"] == pytest.approx(20.0 + 30.0, rel=1e-3) and "bench scale" in report["source"]
    assert anchor["wall_s"] == pytest.approx(0.5 + 900.0, rel=1e-3) and "bench anchors" in anchor["source"]
    assert anchor["task_s"] == pytest.approx(0.5 + 1500.0, rel=1e-3)
    assert out["stages"]["episodes"]["source"] == "e2e fit"
    assert out["measured"]["seconds_per_task"] == 0.01 and "bench scale" in out["measured"]["seconds_per_task_from"]
    assert any("nonexistent" in a for a in out["assumptions"]) and out["goal"]["measured_inputs"]
    half = project({"e2e": TWO_SIZES, "scale": scale | {"segments": 24_254}})
    assert half["stages"]["report"]["task_s"] == pytest.approx(20.0 + 60.0, rel=1e-3)


def test_the_goal_and_sweep_report_the_issue_done_when():
    out = project(TWO_SIZES, workers=48)
    assert [row["workers"] for row in out["sweep"]] == sorted({*SWEEP_WORKERS, 48})
    at = {row["workers"]: row for row in out["sweep"]}
    goal = out["goal"]
    assert goal["workers"] == 64 and goal["wall_h"] == [at[64]["wall_h"], 1.5]
    assert goal["utilisation"] == [at[64]["utilisation"], 0.7]
    assert goal["wall_falls_64_to_128"] == (at[128]["wall_h"] < at[64]["wall_h"])
    assert goal["met"] == (at[64]["wall_h"] <= 1.5 and at[64]["utilisation"] >= 0.7 and goal["wall_falls_64_to_128"])
    assert goal["bounded_by"].endswith(at[64]["bottleneck"])
    # More workers never make this build slower, and past the video's spread it costs more.
    walls = [at[n]["wall_h"] for n in SWEEP_WORKERS]
    assert walls == sorted(walls, reverse=True)


def test_hours_scale_per_hour_parts_but_not_fixed_ones():
    one, two = project(TWO_SIZES, hours=150)["stages"], project(TWO_SIZES, hours=300)["stages"]
    assert two["report"]["task_s"] - one["report"]["task_s"] == pytest.approx(150 * PER_HOUR_S["report"], rel=1e-3)
    assert two["report"]["task_s"] < 2 * one["report"]["task_s"]  # the plots' fixed 20 s counted once


def test_cli_e2e_parses_sizes():
    assert build_parser().parse_args(["bench", "e2e", "--sizes", "4,1"]).sizes == (1.0, 4.0)
    assert build_parser().parse_args(["bench", "e2e"]).sizes is None
    for bad in ("1", "1,1", "0,2", "a,b"):
        with pytest.raises(ValueError):
            parse_sizes(bad)


@pytest.mark.parametrize("bad", ["1", "2,x", "-1,2"])
def test_cli_rejects_bad_sizes_in_one_line(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "e2e", "--sizes", bad])
    assert exc.value.code == 2 and "--sizes" in capsys.readouterr().err


def test_cli_plan_from_two_e2e_files_and_bare_scale_and_anchors_files(tmp_path, capsys):
    files = []
    for name, content in [
        ("small.json", e2e_run(1.0)),
        ("large.json", e2e_run(4.0)),
        (
            "scale.json",
            {"first_build": {}, "seconds_per_task": 0.002, "segments": 48_508, "reductions": {"shards": 3.0}},
        ),
        ("anchors.json", {"ours_s": {"20000000": 800.0}}),
    ]:
        (tmp_path / name).write_text(json.dumps(content))
        files += ["--measured", str(tmp_path / name)]
    assert main(["bench", "plan", *files, "--workers", "32", "--hours", "100", "--groups", "16", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"wall_h", "utilisation", "limited_by", "bottleneck", "bottleneck_reason", "stages", "sweep", "goal"} <= set(
        out
    )
    assert out["workers"] == 32 and out["target"]["hours"] == 100.0 and out["target"]["groups"] == 16
    assert out["stages"]["shard_groups"]["tasks"] == 16 and "bench scale" in out["stages"]["shards"]["source"]
    assert out["measured"]["seconds_per_task"] == 0.002 and out["measured"]["sizes_minutes"] == [1.0, 4.0]
    assert out["stages"]["report"]["fixed_s"] == pytest.approx(20.0, rel=1e-3)


def test_cli_plan_from_one_e2e_sizes_file(tmp_path, capsys):
    path = tmp_path / "e2e.json"
    path.write_text(json.dumps(TWO_SIZES))
    assert main(["bench", "plan", "--measured", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["measured"]["source"] == str(path) and out["target"]["groups"] == 64
    assert set(out["stages"]["video"]) >= {"task_s", "wall_s", "fixed_s", "per_hour_s", "source", "kind", "scaling"}


@pytest.mark.parametrize(
    "content, why",
    [
        ("{not json", "Expecting"),
        (json.dumps({"video": {}}), "stage_task_s"),
        (json.dumps({"stage_task_s": {"video": 1.0}, "data": {"frames_built": 10}}), "ingest"),
        (json.dumps({**e2e_run(1.0), "data": {"frames_built": 0}}), "frames_built"),
        (json.dumps({"runs": [e2e_run(1.0), e2e_run(1.05)]}), "too close"),
        (json.dumps({"e2e": TWO_SIZES, "scale": [1]}), "'scale' must be"),
        (json.dumps({"ours_s": {"10": 1.0}}), "no bench e2e results"),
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
