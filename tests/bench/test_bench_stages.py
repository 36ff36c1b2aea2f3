"""``fleetdata bench stages``: its ROS1 re-chunking keeps every message, its rounds' side orders
are strongly balanced, its intervals are reproducible, and a quick run reports a ratio per stage with both
kinds of worker (timings are not asserted)."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import pytest
from rosbags.rosbag1 import Reader
from rosbags.rosbag1.reader import decompressors

from fleetdata.bench.stages import SIDES, STAGES, median_ci90, rechunk_ros1_bag, side_orders
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate


def _messages(path: Path) -> tuple[list, list]:
    with Reader(path) as reader:
        conns = sorted((c.topic, c.msgtype, c.digest, c.msgdef.data) for c in reader.connections)
        return conns, [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scand")
    generate(SampleDataConfig(out=out, minutes=0.34, width=320, height=180, datasets=("scand",)), progress=False)
    return sorted((out / "scand").glob("jackal_*.bag"))[0]


@pytest.mark.parametrize("compression", [None, "lz4"])
def test_rechunking_keeps_every_message_in_fewer_larger_chunks(bag, tmp_path, compression):
    copy = tmp_path / bag.name
    copy.write_bytes(bag.read_bytes())
    with Reader(bag) as reader:
        before = len(reader.chunk_infos)
    chunks = rechunk_ros1_bag(copy, chunk_bytes=4 << 20, compression=compression)
    assert chunks < before
    assert _messages(copy) == _messages(bag)
    with Reader(copy) as reader:
        assert {c.decompressor for c in reader.chunks.values()} == {decompressors[compression or "none"]}


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_side_orders_run_each_side_after_each_side_itself_included_twice_in_each_place_twice(n):
    rows = side_orders(n)
    assert len(rows) == 2 * n
    assert rows[0] == list(range(n))
    assert all(sorted(row) == list(range(n)) for row in rows)
    assert all(sorted(column) == sorted(2 * list(range(n))) for column in zip(*rows))
    sequence = [side for row in rows for side in row]
    after = Counter(zip(sequence, sequence[1:] + sequence[:1]))  # the cycle: the last row runs before the first
    assert after == {(a, b): 2 for a in range(n) for b in range(n)}


def test_side_orders_refuse_a_single_side():
    with pytest.raises(ValueError, match="at least two sides"):
        side_orders(1)


def test_median_interval_is_reproducible_and_brackets_the_median():
    values = [0.9, 1.3, 1.0, 1.1, 0.95, 1.2, 1.05, 1.02, 0.98, 1.6, 1.01]
    lo, hi = median_ci90(values)
    assert (lo, hi) == median_ci90(values)
    assert lo < 1.02 < hi  # the median
    assert 0.9 < lo and hi < 1.6
    assert median_ci90([1.07] * 9) == (1.07, 1.07)
    assert median_ci90(values, seed=1) != (lo, hi)


@pytest.mark.slow
def test_quick_run_reports_every_stage_on_both_kinds_of_worker():
    from fleetdata.bench.stages import run_bench

    result = run_bench(quick=True)
    for stage in STAGES:
        for kind in ("build_vs_alone", "dask_worker_build_vs_alone", "wrapper_vs_alone"):
            assert result[f"{stage}_{kind}"] > 0
    # As each side's process has it: dask's nanny sets its variables in the process that starts
    # the clusters, and the standalone side, started after them, inherited them once.
    environ = result["environ"]
    assert environ["dask_worker"]["MALLOC_TRIM_THRESHOLD_"] == "65536"
    assert result["task_process"] == {"build": "processes", "dask_worker": "threads"}
    assert "MALLOC_TRIM_THRESHOLD_" not in environ["build"]
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        assert "MALLOC_TRIM_THRESHOLD_" not in environ["alone"]
    seeds = {side: environ[side]["PYTHONHASHSEED"] for side in ("build", "alone", "wrapper")}
    assert len(set(seeds.values())) == 1, seeds
    assert set(result["first_use_s"]) == {"build", "dask_worker", "alone", "wrapper"}
    assert [b["compression"] for b in result["data"]["ros1_bags"].values()] == ["none", "lz4"]
    # Video runs in the full rounds only, every other stage in the partial ones too.
    rounds = result["rounds"]
    for side in ("build", "dask_worker", "alone", "wrapper"):
        runs = result["runs_s"][side]
        assert len(runs) == rounds["full"] + rounds["partial"]
        assert sum("video" in r for r in runs) == rounds["full"]
        assert all(r[s] > 0 for r in runs for s in rounds["partial_reruns"])
    assert rounds["partial_until"] == "preferences"  # the last re-run stage: the partial builds skip the report
    assert rounds["side_orders"] == [[SIDES[j] for j in row] for row in side_orders(len(SIDES))]
    assert set(result["client_cpu_ms_per_task"]) == {"build", "dask_worker"}
    assert all(ms > 0 for ms in result["client_cpu_ms_per_task"].values())
    for stage in STAGES:
        lo, hi = result["ci90"][f"{stage}_build_vs_alone"]
        assert 0 < lo <= hi
