"""bench scale at a small size: the real graph of metadata-only tasks, built and rebuilt, and the
serial reductions timed on synthetic inputs."""

from fleetdata.bench.scale import REDUCTION_STAGES, run_bench
from fleetdata.dags.graph import PRODUCTS, STAGES
from fleetdata.pipeline.shards.groups import DEFAULT_GROUPS
from fleetdata.schemas import layout


def test_bench_scale_builds_then_skips_every_task():
    segments = 300
    result = run_bench(segments=segments)
    stages = PRODUCTS["pretrain"].stages
    per_source = sum(STAGES[s].per_source for s in stages)
    grouped = sum(STAGES[s].group_count is not None for s in stages)
    reductions = len(stages) - per_source - grouped
    # bench scale's sources: robot_<i % 281>/seg_<i>.bin of dataset fleet (one shard group per hash bucket hit).
    groups = {
        layout.shard_group("fleet", f"robot_{i % 281:03d}/seg_{i:06d}.bin", DEFAULT_GROUPS) for i in range(segments)
    }
    tasks = segments * per_source + grouped * len(groups) + reductions
    first, noop = result["first_build"], result["noop_rebuild"]
    assert first["tasks"] == noop["tasks"] == tasks
    assert first["skipped"] == 0 and noop["skipped"] == tasks
    assert first["sources"] == {"locations": segments, "hashed": segments, "cached": 0}
    assert noop["sources"] == {"locations": segments, "hashed": 0, "cached": segments}
    for build in (first, noop):
        assert all(build[k] >= 0 for k in ("discover_s", "fingerprint_s", "graph_s", "submit_s", "run_s", "manifest_s"))
        assert build["peak_rss_client_gb"] > 0
    assert set(result["goals"]) == {
        "plan_submit_manifest_s",
        "peak_rss_client_gb",
        "noop_rebuild_s",
        "serial_reduction_s",
        "met",
    }
    # Every timed reduction is a reduction stage of the graph, as bench plan reads them.
    assert set(result["reductions"]) == set(REDUCTION_STAGES.values())
    assert all(not STAGES[s].per_source and STAGES[s].group_count is None for s in result["reductions"])
    details = result["reduction_details"]
    assert details["quarantine_merge"]["parts"] == 4 * segments + DEFAULT_GROUPS
    assert details["report_merge"]["segments"] == segments
