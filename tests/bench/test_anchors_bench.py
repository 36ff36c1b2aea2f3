"""Smoke test of the benchmark: JSON shape and keys (timings are not asserted)."""

import json

from fleetdata.bench import anchors as bench


def test_bench_smoke(capsys):
    assert bench.main(["--sizes", "700", "1000", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "ours_s",
        "sklearn_s",
        "kmc_s",
        "kmc_skipped",
        "ours_vs_sklearn",
        "ours_vs_sklearn_cpu",
        "kmc_vs_ours",
        "min_cluster_ok",
        "peak_rss_gib",
        "settings",
    ):
        assert key in out
    assert set(out["ours_s"]) == {"700", "1000"} and set(out["sklearn_s"]) == {"700", "1000"}
    assert set(out["kmc_s"]) == {"700"} and out["kmc_skipped"] is None
    assert set(out["ours_no_init_refine_s"]) == {"1000"}
    assert out["min_cluster_ok"] is True
    assert out["min_cluster"]["kmc"]["700"] >= 700 // 256
    pools = out["thread_pools"]
    assert pools["threadpool_limits_ms"] > 0 and pools["one_blas_thread_ms"] > 0 and pools["shared_objects"] > 0
