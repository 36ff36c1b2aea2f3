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
    assert result["hours_per_core_hour"] > 0 and set(result["stage_task_s"]) >= {"ingest", "video", "shards", "report"}
