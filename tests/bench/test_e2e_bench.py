"""Smoke test of ``fleetdata bench e2e`` on a small video: the JSON's keys and their consistency
(timings are not asserted)."""

from __future__ import annotations

import pytest

from fleetdata.bench.e2e import run_bench


def test_e2e_bench_builds_the_generated_logs_and_reports_its_ratios():
    result = run_bench(minutes=0.34, size=(320, 180))
    data = result["data"]
    assert data["logs"] == 2 and data["size"] == [320, 180]
    # Every decodable frame reaches the build.
    assert abs(data["frames_built"] - data["frames_in"]) <= 0.01 * data["frames_in"]  # a tick may reuse a frame
    assert result["build_vs_decode"] == pytest.approx(result["build_s"] / result["decode_s"], rel=0.05)
    assert result["decode_s"] == min(result["decode_runs_s"])
    mean_decode_s = sum(result["decode_runs_s"]) / 2
    assert result["build_vs_decode_bracketed"] == pytest.approx(result["build_s"] / mean_decode_s, rel=0.05)
    assert result["build_vs_decode_bracketed"] <= result["build_vs_decode"]
    assert result["hours_per_core_hour"] > 0 and set(result["stage_task_s"]) >= {"ingest", "video", "shards", "report"}


def test_stage_seconds_sums_counts_and_keeps_the_longest_task():
    from fleetdata.bench.e2e import stage_seconds
    from fleetdata.dags.tasks import TaskResult

    results = [
        TaskResult(f"k{i}", stage, "", True, False, [], {}, seconds=s)
        for i, (stage, s) in enumerate([("video", 2.0), ("ingest", 0.5), ("video", 3.0), ("report", 1.0)])
    ]
    total_s, longest_s, tasks = stage_seconds(results)
    assert total_s == {"video": 5.0, "ingest": 0.5, "report": 1.0} and list(total_s) == ["video", "ingest", "report"]
    assert longest_s == {"video": 3.0, "ingest": 0.5, "report": 1.0} and tasks == {"video": 2, "ingest": 1, "report": 1}


@pytest.mark.slow
def test_e2e_sizes_measure_each_size_for_bench_plan():
    from fleetdata.bench.e2e import run_sizes
    from fleetdata.bench.plan import project

    result = run_sizes((0.7, 1.0), size=(320, 180))
    small, large = result["runs"]
    assert result["sizes_minutes"] == [0.7, 1.0] and large["data"]["frames_built"] > small["data"]["frames_built"]
    for run in result["runs"]:
        assert set(run["stage_tasks"]) == set(run["stage_task_s"]) == set(run["stage_max_task_s"])
        assert all(run["stage_max_task_s"][s] <= run["stage_task_s"][s] for s in run["stage_task_s"])
    assert project(result)["measured"]["sizes_minutes"] == [0.7, 1.0]
