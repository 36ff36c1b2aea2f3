"""One build over healthy logs plus every damaged input of the fault corpus (tests/fault_corpus.py
and each area's tests/fault_corpus_<area>.py: decoders, containers, stamps): each damaged input
costs only itself (its named reason, no failed task), the build validates, and the healthy logs'
per-log artefacts are byte-identical to a build over the healthy logs alone."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.schemas.tables import QUARANTINE_REASONS
from tests import fault_corpus_containers, fault_corpus_decoders, fault_corpus_stamps
from tests.builds import ALL_TRAIN_K8, source
from tests.fault_corpus import JACKAL, SACSON, build_reasons, corpus_sources, make_corpus

AREAS = (fault_corpus_decoders, fault_corpus_containers, fault_corpus_stamps)
ROUND_ONE_AND_TWO = 39  # kinds of tests/fault_corpus.py itself (rounds one and two)

# Per-log artefact folders that depend on nothing but the log (samples/shards/anchors use data-derived scales).
PER_LOG = ("timeline", "frames", "labels")
PER_LOG_UNTIL = "labels"  # the reference build stops once the per-log artefacts are made


@pytest.fixture(scope="module")
def gnm_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gnm")
    generate(SampleDataConfig(out=out, seed=4, minutes=0.34, width=320, height=180, datasets=("gnm",)), progress=False)
    return out


def _healthy(sample_dir: Path, gnm_dir: Path, root: Path) -> list[dict]:
    """Copy one log of each container under ``root``; return their build sources."""
    seg = sorted((sample_dir / "fleet").glob("*/*"))[0]
    gnm = next(p for p in sorted((gnm_dir / "gnm").iterdir()) if p.is_dir())
    for rel, src in [
        (JACKAL, sample_dir / JACKAL),
        (SACSON, sample_dir / SACSON),
        (str(seg.relative_to(sample_dir)), seg),
        (f"gnm/{gnm.name}", gnm),
    ]:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copyfile)(src, root / rel)
    if not (root / "calibration").exists():
        shutil.copytree(sample_dir / "calibration", root / "calibration")
    return [
        source("scand_jackal", root, glob=JACKAL),
        source("sacson", root, glob=SACSON),
        source("fleet", root, glob=str(seg.relative_to(sample_dir))),
        source("gnm_processed", root, glob="gnm/*", robot_instance="gnm-01"),
    ]


def _per_log_files(out: Path, episode_ids: set[str]) -> dict[str, bytes]:
    """The per-log artefacts of those episodes, by path relative to the build."""
    files = {}
    for folder in PER_LOG:
        for p in sorted((out / folder).rglob("*")):
            if p.is_file() and any(e in p.name for e in episode_ids):
                files[str(p.relative_to(out))] = p.read_bytes()
    return files


def test_every_damaged_input_costs_only_itself(sample_dir: Path, gnm_dir: Path, tmp_path: Path, tiny_build):
    healthy_root, root = tmp_path / "healthy", tmp_path / "root"
    healthy_root.mkdir()
    clean_sources = _healthy(sample_dir, gnm_dir, healthy_root)
    _, clean_out, clean = tiny_build("clean", sources=clean_sources, params=ALL_TRAIN_K8, until=PER_LOG_UNTIL)
    assert not clean.failed, [r.error for r in clean.failed]
    faults = make_corpus(sample_dir, gnm_dir, root)
    for area in AREAS:
        faults += area.write_faults(sample_dir, gnm_dir, root)
    # Every area writes into fault_corpus's own group folders, so corpus_sources covers them all.
    sources = _healthy(sample_dir, gnm_dir, root) + corpus_sources(root)
    out, _, by_source = build_reasons(tiny_build, "corpus", sources)
    wrong = {
        f.path: (f.reason, sorted(by_source.get(f.path, ())))
        for f in faults
        if f.reason not in by_source.get(f.path, set())
    }
    assert not wrong, f"expected reason, got: {wrong}"
    assert {f.reason for f in faults} <= set(QUARANTINE_REASONS)
    reasons = {f.reason for f in faults}
    print(f"\nfault corpus: {len(faults)} damaged inputs, {len(reasons)} distinct reasons: {sorted(reasons)}")
    assert len(faults) >= ROUND_ONE_AND_TWO + 30 and len(reasons) >= 14
    assert len({f.path for f in faults}) == len(faults)  # one fault per damaged input

    # Healthy logs: same episodes, byte-identical per-log artefacts.
    healthy = {"scand/", "sacson/", "fleet/", "gnm/"}
    eps = [
        e
        for e in pq.read_table(out / "episodes.parquet").to_pylist()
        if any(e["source"].startswith(h) for h in healthy)
    ]
    assert eps == pq.read_table(clean_out / "episodes.parquet").to_pylist()
    ids = {e["episode_id"] for e in eps}
    a, b = _per_log_files(clean_out, ids), _per_log_files(out, ids)
    assert {k.split("/")[0] for k in a} == set(PER_LOG) and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
