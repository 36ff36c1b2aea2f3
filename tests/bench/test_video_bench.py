"""Smoke test of ``fleetdata bench video`` on its quick clip: the JSON's keys and their
consistency (timings are not asserted)."""

from __future__ import annotations

import pytest

from fleetdata.bench.video import run_bench


def test_video_bench_reports_the_stage_against_decoding():
    result = run_bench(quick=True)  # shorter clips give no episode (too short for one sample)
    assert result["frames"] == 100
    for key in ("decode_fps", "ours_fps", "stage_fps", "stage_decode_fps"):
        assert result[key] > 0
    assert result["stage_vs_decode"] == pytest.approx(result["stage_fps"] / result["stage_decode_fps"], abs=0.01)
    assert result["ours_vs_decode"] == pytest.approx(result["ours_fps"] / result["decode_fps"], abs=0.01)
    assert set(result["cpu_ms_per_frame"]) == {"decode", "ours", "naive", "naive_cached_maps", "stage"}
