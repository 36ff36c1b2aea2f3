"""Smoke test of the benchmark: JSON shape and keys (timings are not asserted)."""

import json

from fleetdata.bench import anchors as bench


def test_bench_smoke(capsys):
    assert bench.main(["--sizes", "700", "1000", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "ours_s",
        "sklearn_s",
        "kmc_s_2e4",
        "ours_vs_sklearn_1e6",
        "kmc_vs_ours_2e4",
        "min_cluster_ok",
        "settings",
    ):
        assert key in out
    assert set(out["ours_s"]) == {"700", "1000"} and set(out["sklearn_s"]) == {"700", "1000"}
    assert out["min_cluster_ok"] is True
    assert out["min_cluster"]["kmc"]["700"] >= 700 // 256
