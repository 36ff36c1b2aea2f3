"""bench scale at a small size: the real graph of metadata-only tasks, built and rebuilt."""

from fleetdata.bench.scale import run_bench
from fleetdata.dags.graph import PRODUCTS, STAGES


def test_bench_scale_builds_then_skips_every_task():
    segments = 300
    result = run_bench(segments=segments)
    stages = PRODUCTS["pretrain"].stages
    per_source = sum(STAGES[s].per_source for s in stages)
    tasks = segments * per_source + len(stages) - per_source
    first, noop = result["first_build"], result["noop_rebuild"]
    assert first["tasks"] == noop["tasks"] == tasks
    assert first["skipped"] == 0 and noop["skipped"] == tasks
    assert first["sources"] == {"locations": segments, "hashed": segments, "cached": 0}
    assert noop["sources"] == {"locations": segments, "hashed": 0, "cached": segments}
    for build in (first, noop):
        assert all(build[k] >= 0 for k in ("discover_s", "fingerprint_s", "graph_s", "submit_s", "run_s", "manifest_s"))
        assert build["peak_rss_client_gb"] > 0
    assert set(result["goals"]) == {"plan_submit_manifest_s", "peak_rss_client_gb", "noop_rebuild_s", "met"}
