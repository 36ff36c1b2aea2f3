"""The build runner: deterministic manifests, cluster parity, crash safety, incrementality."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from distributed import Client
from distributed.diagnostics.plugin import SchedulerPlugin

from fleetdata.dags import graph
from fleetdata.dags.graph import Product, StageDef
from fleetdata.dags.manifest import validate_build
from fleetdata.dags.runner import MESSAGE_BATCHES, local_cluster, run_build
from fleetdata.dags.stages import ingest_task
from fleetdata.dags.tasks import TaskOutput
from tests.builds import source, source_ref, write_spec


def _tmp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*.tmp")]


def test_two_builds_give_identical_manifests_and_validate(sample_dir: Path, tmp_path: Path):
    spec = write_spec(tmp_path, root=sample_dir)
    a = run_build(spec, tmp_path / "a", workers=2, progress=False)
    b = run_build(spec, tmp_path / "b", workers=1, progress=False)
    assert not a.failed and not b.failed
    assert (tmp_path / "a/manifest.json").read_bytes() == (tmp_path / "b/manifest.json").read_bytes()
    assert validate_build(tmp_path / "a") == []
    # Re-running skips everything, after verifying checksums.
    again = run_build(spec, tmp_path / "a", workers=2, progress=False)
    assert all(r.skipped for r in again.results)
    # A tampered artefact is found by validate and re-made by the next build.
    victim = next((tmp_path / "a/timeline").glob("*.parquet"))
    victim.write_bytes(victim.read_bytes()[:-10])
    assert any("sha256 differs" in p or "cannot read" in p for p in validate_build(tmp_path / "a"))
    fixed = run_build(spec, tmp_path / "a", workers=2, progress=False)
    assert sum(not r.skipped for r in fixed.results) >= 1
    assert (tmp_path / "a/manifest.json").read_bytes() == (tmp_path / "b/manifest.json").read_bytes()


def test_build_on_a_real_scheduler_with_two_workers_matches_local(sample_dir: Path, tmp_path: Path, dask_cluster):
    spec = write_spec(tmp_path, root=sample_dir)
    local = run_build(spec, tmp_path / "local", workers=2, progress=False)
    address = dask_cluster([None, None])
    remote = run_build(spec, tmp_path / "remote", scheduler=address, progress=False)
    assert not local.failed and not remote.failed
    assert (tmp_path / "local/manifest.json").read_bytes() == (tmp_path / "remote/manifest.json").read_bytes()
    # Targets the shards leave out (dropped camera frames) are quarantined, none silently.
    shards = next(r for r in local.results if r.stage == "shards")
    left_out = sum(c["excluded"] for c in shards.payload["splits"].values())
    rows = pq.read_table(tmp_path / "local/quarantine.parquet").to_pylist()
    spans = [r for r in rows if r["stage"] == "shards"]
    assert all(r["reason"] == "missing_frame" and r["episode_id"] and r["t_start_ns"] <= r["t_end_ns"] for r in spans)
    assert sum(int(r["detail"].split(": ", 1)[1].split(" ", 1)[0]) for r in spans) == left_out


class _GraphMessages(SchedulerPlugin):
    """Records the keys of each update-graph message the scheduler gets."""

    name = "test-graph-messages"

    def __init__(self):
        self.messages: list[set[str]] = []

    def update_graph(self, scheduler, *, keys, **kwargs):
        self.messages.append({str(k) for k in keys})


def test_a_stage_reaches_the_scheduler_in_one_message_and_results_return_in_one_gather_per_wait(
    tiny_build, tmp_path: Path, monkeypatch
):
    gathers = []
    real_gather = Client._gather

    def counted(self, *args, **kwargs):
        gathers.append(args)
        return real_gather(self, *args, **kwargs)

    reference = tiny_build(workers=1, until="samples")
    with local_cluster(1) as cluster, Client(cluster) as client:
        client.register_plugin(_GraphMessages())
        monkeypatch.setattr(Client, "_gather", counted)
        report = run_build(
            reference.spec, tmp_path / "b", scheduler=cluster.scheduler_address, progress=False, until="samples"
        )
        messages = cluster.scheduler.plugins[_GraphMessages.name].messages
    assert not report.failed
    assert (tmp_path / "b/manifest.json").read_bytes() == (reference.out / "manifest.json").read_bytes()
    per_stage = {}
    for keys in messages:
        for stage in {k.rsplit("-", 1)[0] for k in keys}:
            per_stage[stage] = per_stage.get(stage, 0) + 1
    batches = {
        s: sum(k.startswith(f"{s}-") for m in messages for k in m) for s in ("ingest", "video", "labels", "samples")
    }
    # Several batches a stage, or one message proves nothing; up to MESSAGE_BATCHES go in one.
    assert 2 <= min(batches.values()) and max(batches.values()) <= MESSAGE_BATCHES, batches
    assert all(per_stage[s] == 1 for s in batches), per_stage
    # One gather for the fingerprints, one when samples wait for normalize, one at the end: not one a batch.
    assert len(gathers) == 3, len(gathers)


def test_sigkill_mid_build_then_rerun_completes_identically(tiny_build, tmp_path: Path):
    spec, reference, _ = tiny_build(workers=1)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "fleetdata.cli", "build", str(spec), "--out", str(out), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / ".tasks").rglob("*.json")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists(), "killed before the end"
    report = run_build(spec, out, workers=1, progress=False)
    assert any(r.skipped for r in report.results) and any(not r.skipped for r in report.results)
    assert (out / "manifest.json").read_bytes() == (reference / "manifest.json").read_bytes()
    assert _tmp_files(out) == []


def test_adding_one_source_reruns_only_its_tasks_and_the_reductions(sample_dir: Path, tmp_path: Path, tiny_build):
    extra_root = tmp_path / "extra"
    (extra_root / "scand").mkdir(parents=True)
    shutil.copy(sample_dir / "scand/jackal_000.bag", extra_root / "scand/jackal_777.bag")
    shutil.copytree(sample_dir / "calibration", extra_root / "calibration")
    out = tmp_path / "inc"
    first = tiny_build(out=out).report
    n_sources = sum(r.stage == "ingest" for r in first.results)
    extra = [source("scand_jackal", extra_root, glob="scand/jackal_777.bag")]
    counts = tiny_build(out=out, extra_sources=extra).report.counts()
    assert counts["ingest"]["ran"] == 1 and counts["ingest"]["skipped"] == n_sources
    assert counts["episodes"]["ran"] == 1 and counts["quarantine"]["ran"] == 1
    assert counts["video"]["ran"] == 1 and counts["video"]["skipped"] == n_sources
    # Labels and normalised samples: only the new log's; the frozen scale keeps the others' keys.
    assert counts["labels"]["ran"] == 1 and counts["normalize"]["ran"] == 1
    assert counts["samples"]["ran"] == 1 and counts["samples"]["skipped"] == n_sources
    assert validate_build(out) == []


def _explode_on_spot(root: Path, ref, registry, *, upstream, **params) -> TaskOutput:
    if "spot" in ref.source:
        raise RuntimeError("synthetic failure for the test")
    return ingest_task(root, ref, registry, upstream=upstream, **params)


def test_a_failing_task_is_reported_and_the_rest_goes_on(tiny_build, monkeypatch):
    monkeypatch.setitem(
        graph.STAGES,
        "ingest",
        StageDef("ingest", "test-explode", _explode_on_spot, True, params_key=("timeline", "split")),
    )
    monkeypatch.setitem(graph.PRODUCTS, "pretrain", Product("pretrain", ("ingest", "episodes", "quarantine"), None))
    _, out, report = tiny_build(processes=False)
    failed = report.failed
    assert len(failed) == 1 and "spot_000.bag" in failed[0].label and "synthetic failure" in failed[0].error
    counts = report.counts()
    assert counts["ingest"]["ran"] == sum(r.stage == "ingest" for r in report.results) - 1
    assert counts["episodes"]["ran"] == 1 and counts["quarantine"]["ran"] == 1
    q = pq.read_table(out / "quarantine.parquet").to_pylist()
    assert any(r["reason"] == "task_failed" and "spot_000.bag" in r["detail"] for r in q)
    episodes = pq.read_table(out / "episodes.parquet").to_pylist()
    assert {e["dataset"] for e in episodes} == {"fleet", "scand_jackal", "sacson"}


@pytest.mark.parametrize("product, datasets", [("fleet_sft", {"fleet"})])
def test_products_select_their_datasets(tiny_build, product, datasets):
    _, out, report = tiny_build(workers=1, product=product)
    assert not report.failed
    assert {e["dataset"] for e in pq.read_table(out / "episodes.parquet").to_pylist()} == datasets


def test_a_source_fingerprint_covers_its_datasets_registry_entry(sample_dir: Path):
    import dataclasses

    from fleetdata.dags import fingerprints as stages
    from fleetdata.schemas.registry import Registry, packaged_registry

    ref = source_ref(sample_dir, "scand/jackal_000.bag")
    registry = packaged_registry()
    before = stages.source_fingerprint(ref, registry)
    datasets = registry.datasets
    jackal = datasets["scand_jackal"]
    edited = dataclasses.replace(jackal, camera=dataclasses.replace(jackal.camera, view_hfov_deg=50.0))
    assert stages.source_fingerprint(ref, Registry(datasets | {"scand_jackal": edited}, registry.embodiments)) != before
    other = Registry(datasets | {"fleet": dataclasses.replace(datasets["fleet"], id=7)}, registry.embodiments)
    assert stages.source_fingerprint(ref, other) == before  # another dataset's edit
    own = registry.embodiments[jackal.embodiment]
    faster = dataclasses.replace(own, max_speed_mps=own.max_speed_mps + 1)
    assert (
        stages.source_fingerprint(ref, Registry(datasets, registry.embodiments | {jackal.embodiment: faster})) != before
    )
