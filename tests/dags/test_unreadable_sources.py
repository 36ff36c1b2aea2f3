"""One odd file under a source root costs only itself: broken links, link loops, a folder where a
bag should be and a file name that is not UTF-8 each get a named quarantine row (or build, when
the file itself is fine), and the healthy log beside them builds as usual."""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fleetdata.dags.manifest import validate_build
from fleetdata.dags.spec import SpecError, load_spec
from tests.builds import ALL_TRAIN, source, write_spec


def test_odd_files_under_a_source_root_cost_only_themselves(sample_dir: Path, tmp_path: Path, tiny_build):
    root = tmp_path / "root"
    (root / "scand").mkdir(parents=True)
    (root / "calibration").mkdir()
    (root / "calibration/jackal-01.json").write_bytes((sample_dir / "calibration/jackal-01.json").read_bytes())
    bag = (sample_dir / "scand/jackal_000.bag").read_bytes()
    (root / "scand/jackal_000.bag").write_bytes(bag)
    os.symlink("loop.bag", root / "scand/loop.bag")  # a link to itself
    os.symlink("nowhere/gone.bag", root / "scand/gone.bag")  # a broken link
    (root / "scand/dir.bag").mkdir()  # a folder where a bag should be
    with open(os.path.join(os.fsencode(root / "scand"), b"latin1_\xe9.bag"), "wb") as fh:  # not UTF-8
        fh.write(bag)
    _, out, report = tiny_build("odd", sources=[source("scand_jackal", root, glob="scand/*.bag")], params=ALL_TRAIN)
    assert not report.failed, [r.error for r in report.failed]
    assert validate_build(out) == []
    rows = pq.read_table(out / "quarantine.parquet").to_pylist()
    reasons = {r["source"]: r["reason"] for r in rows if r["reason"] != "missing_frame"}
    assert reasons == {
        "scand/loop.bag": "unreadable_file",
        "scand/gone.bag": "unreadable_file",
        "scand/dir.bag": "unreadable",
    }
    assert all(r["source"] in r["detail"] for r in rows if r["source"] in reasons)
    sources = set(pq.read_table(out / "episodes.parquet", columns=["source"]).column("source").to_pylist())
    assert sources == {"scand/jackal_000.bag", "scand/latin1_\\xe9.bag"}, "the name keeps its byte, escaped"
    assert "task_failed" not in {r["reason"] for r in rows}


def test_an_absolute_glob_is_a_spec_error(tmp_path: Path):
    spec = write_spec(tmp_path, sources=[source("fleet", tmp_path, glob="/data/*")])
    with pytest.raises(SpecError, match="absolute"):
        load_spec(spec)
