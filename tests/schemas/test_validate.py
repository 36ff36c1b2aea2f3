"""`fleetdata validate` finds what a build's manifest does not account for, and reductions re-run
when an input they read is re-made."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fleetdata.dags.manifest import validate_build
from fleetdata.dags.runner import run_build


@pytest.fixture(scope="module")
def built(tiny_build) -> tuple[Path, Path]:
    """(spec, build) of the sample spec, built once; tests mutate copies of it."""
    spec, out, report = tiny_build("validate")
    assert not report.failed
    return spec, out


def _copy(build: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(build, out)
    return out


def test_a_clean_build_has_no_problems(built):
    assert validate_build(built[1]) == []


def test_an_extra_file_is_flagged_by_name(built, tmp_path: Path):
    build = _copy(built[1], tmp_path)
    (build / "samples/stray.parquet").write_bytes(b"not listed")
    (build / "notes.txt").write_text("left at the root")
    problems = validate_build(build)
    assert any(p.startswith("samples/stray.parquet:") and "not listed" in p for p in problems)
    assert any(p.startswith("notes.txt:") for p in problems)
    assert len(problems) == 2


def test_a_tampered_missing_or_unreadable_marker_is_flagged_by_name(built, tmp_path: Path):
    build = _copy(built[1], tmp_path)
    markers = sorted((build / ".tasks/samples").glob("*.json"))
    tampered, gone, garbled = markers[:3]
    record = json.loads(tampered.read_text())
    record["artefacts"][0]["sha256"] = "0" * 64
    tampered.write_text(json.dumps(record))
    gone.unlink()
    garbled.write_text("{not json")
    problems = validate_build(build)
    rel = lambda p: p.relative_to(build).as_posix()  # noqa: E731
    assert any(p.startswith(f"{rel(tampered)}:") and "disagrees" in p for p in problems)
    assert any(p.startswith(f"{rel(gone)}:") and "missing" in p for p in problems)
    assert any(p.startswith(f"{rel(garbled)}:") and "unreadable" in p for p in problems)
    assert len(problems) == 3


def test_a_restored_samples_file_re_runs_the_reductions_that_read_it(built, tmp_path: Path):
    spec, original = built
    build = _copy(original, tmp_path)
    victim = sorted((build / "samples").glob("*.parquet"))[0]
    victim.unlink()
    assert any(p.startswith(f"samples/{victim.name}: missing") for p in validate_build(build))
    counts = run_build(spec, build, workers=2, progress=False).counts()
    assert counts["samples"]["ran"] == 1
    for stage in ("anchors", "shards", "report"):
        assert counts[stage]["ran"] == 1, stage
    assert counts["ingest"]["ran"] == 0 and counts["video"]["ran"] == 0
    assert validate_build(build) == []
    assert (build / "manifest.json").read_bytes() == (original / "manifest.json").read_bytes()
