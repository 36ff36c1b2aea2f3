"""A dataset's context stride end to end: the registry entry reaches the labels through the build,
the shards and loaders cut strided windows from real frames, a changed stride re-labels, and
preference pairs take their context at the same stride."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.dags.fingerprints import source_fingerprint
from fleetdata.dags.manifest import validate_build
from fleetdata.dags.stages import ingest_task, labels_task
from fleetdata.dags.tasks import TaskResult
from fleetdata.loaders import ChunkSamples
from fleetdata.pipeline.preferences.stage import extract_preferences
from fleetdata.schemas.registry import build_registry, packaged_registry
from tests.builds import ALL_TRAIN, source_ref
from tests.fleet_logs import FLEET, ingest_fleet_logs, write_frames


def _jackal(stride: int) -> dict:
    """The packaged SCAND Jackal dataset entry with ``context_stride: stride``."""
    return packaged_registry().document()["datasets"]["scand_jackal"] | {"context_stride": stride}


def _strided(stride: int) -> dict:
    """Spec overrides: the sample SCAND Jackal log, its dataset entry at ``stride``, all in train."""
    return {"only": ["scand_jackal"], "datasets": {"scand_jackal": _jackal(stride)}, "params": ALL_TRAIN}


def _decode(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR_RGB).transpose(2, 0, 1)


def test_the_labels_task_takes_the_stride_of_the_dataset_entry(sample_dir: Path, tmp_path: Path):
    ref = source_ref(sample_dir, "scand/jackal_000.bag")
    registry = build_registry(inline={"datasets": {"scand_jackal": _jackal(3)}})
    # The source fingerprint (the labels task's key) holds the entry: a changed stride re-labels.
    assert source_fingerprint(ref, registry) != source_fingerprint(ref, packaged_registry())
    ingest = ingest_task(tmp_path, ref, registry, upstream=[])
    upstream = [TaskResult("ingest", "ingest", ref.source, True, False, [], ingest.payload)]
    labelled = labels_task(tmp_path, ref, registry, upstream=upstream).payload["labelled"]
    assert labelled and all(e["rows"] > 0 for e in labelled)
    for e in labelled:
        samples = pq.read_table(tmp_path / f"labels/{e['episode_id']}.parquet")
        assert set(samples.column("context_stride").to_pylist()) == {3}
        assert min(samples.column("tick").to_pylist()) >= 30


@pytest.mark.slow
def test_a_strided_dataset_builds_validates_and_loads_strided_windows(tiny_build):
    _, out, report = tiny_build("strided", **_strided(3))
    assert not report.failed
    assert validate_build(out) == []
    samples = pq.read_table(out / "samples").to_pylist()
    assert samples and {s["context_stride"] for s in samples} == {3}
    # The 15 Hz camera gives 11 distinct images 150 ms apart (8 or 9 of them at stride 1).
    assert {s["context_distinct_frames"] for s in samples} == {11}
    ds = ChunkSamples(str(out), "train")
    frames = {p.stem: pq.read_table(p) for p in (out / "frames").glob("*.parquet")}
    for i in np.linspace(0, len(ds) - 1, 12).astype(int):
        sample = ds[int(i)]
        ep, t = sample["episode_id"], int(sample["tick"])
        jpeg = dict(zip(frames[ep].column("tick").to_pylist(), frames[ep].column("jpeg").to_pylist()))
        want = np.stack([_decode(jpeg[k]) for k in range(t - 30, t + 1, 3)])
        assert int(sample["context_stride"]) == 3 and np.array_equal(sample["obs"].numpy(), want)

    # A changed stride re-labels (and re-runs what depends on the labels), nothing upstream.
    again = tiny_build("strided", out=out, **_strided(2)).report
    assert not again.failed and validate_build(out) == []
    ran = {r.stage for r in again.results if not r.skipped}
    assert {"labels", "samples", "shards"} <= ran
    assert {s["context_stride"] for s in pq.read_table(out / "samples").to_pylist()} == {2}


def _pairs(log, frames_dir: Path, stride: int):
    """The log's preference pairs with the fleet dataset's context stride set to ``stride``."""
    return extract_preferences(
        log.ref.path, replace(FLEET, context_stride=stride), log.episodes, log.timelines, frames_dir, None, None
    )


def test_preference_pairs_take_their_context_at_the_dataset_stride(sample_dir: Path, tmp_path: Path):
    frames_dir = tmp_path / "frames"
    logs = ingest_fleet_logs(sample_dir, frames_dir)
    log = logs[0]
    base, strided = _pairs(log, frames_dir, 1), _pairs(log, frames_dir, 2)
    assert strided.pairs.num_rows == base.pairs.num_rows > 0
    for row in strided.pairs.to_pylist():
        ticks = range(row["tick"] - 20, row["tick"] + 1, 2)
        # The test frames encode their tick in the red channel (tick * 7 mod 256).
        reds = [int(np.median(_decode(j)[0])) for j in row["context_frames"]]
        assert all(abs(r - (k * 7) % 256) <= 2 for r, k in zip(reds, ticks)), (reds, list(ticks))
    # A frame between two context frames is not needed; one at a context tick is.
    ep_id = log.episodes[0]["episode_id"]
    t0 = base.pairs.column("tick")[0].as_py()
    ticks = np.arange(log.timelines[ep_id].num_rows)
    between, context = tmp_path / "between", tmp_path / "context"
    write_frames(between, ep_id, ticks[ticks != t0 - 3])
    write_frames(context, ep_id, ticks[ticks != t0 - 4])
    assert _pairs(log, between, 2).pairs.num_rows == base.pairs.num_rows
    assert _pairs(log, context, 2).skipped["context_missing"] == 1
