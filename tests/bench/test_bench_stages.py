"""``fleetdata bench stages``: its ROS1 re-chunking keeps every message, and a quick run reports
a ratio per stage with both kinds of worker (timings are not asserted)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from rosbags.rosbag1 import Reader
from rosbags.rosbag1.reader import decompressors

from fleetdata.bench.stages import STAGES, rechunk_ros1_bag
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
    assert environ["alone"]["PYTHONHASHSEED"] == environ["build"]["PYTHONHASHSEED"]
    assert [b["compression"] for b in result["data"]["ros1_bags"].values()] == ["none", "lz4"]
    # Video runs in the full rounds only, every other stage in the partial ones too.
    rounds = result["rounds"]
    for side in ("build", "dask_worker", "alone", "wrapper"):
        runs = result["runs_s"][side]
        assert len(runs) == rounds["full"] + rounds["partial"]
        assert sum("video" in r for r in runs) == rounds["full"]
        assert all(r[s] > 0 for r in runs for s in rounds["partial_reruns"])
    assert rounds["partial_until"] == "preferences"  # the last re-run stage: the partial builds skip the report
