"""A release log's companions (the files its reader opens beside the log) travel with it: the spec
names them, the source fingerprint covers them, and a task on a worker without the source's disk
fetches them into one tree that keeps their places, so the reader finds them. The store here is
fsspec's in-process memory filesystem, a URL store like s3:// (the moto S3 build is in
test_object_store.py)."""

from __future__ import annotations

from pathlib import Path

import fsspec
import pytest

from fleetdata.dags.fingerprints import source_fingerprint
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.dags.tasks import _local_source
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.schemas.registry import packaged_registry
from tests.builds import source, write_spec

REGISTRY = packaged_registry()
ROOT_URL = "memory://companions/release"


@pytest.fixture(scope="module")
def remote_release(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("egowalk_release")
    generate(
        SampleDataConfig(out=out, seed=3, minutes=0.34, width=320, height=200, datasets=("egowalk",)), progress=False
    )
    fs = fsspec.filesystem("memory")
    fs.put(str(out / "egowalk"), f"{ROOT_URL}/egowalk", recursive=True)
    yield out
    fs.rm("memory://companions", recursive=True)


def _refs(tmp_path: Path):
    egowalk = source("egowalk", ROOT_URL, glob="egowalk/data/*.parquet", robot_instance="w-01")
    return resolve_sources(load_spec(write_spec(tmp_path, name="companions", sources=[egowalk])))


def test_the_spec_names_the_companions_and_the_fingerprint_covers_them(remote_release, tmp_path):
    (ref,) = _refs(tmp_path)
    assert ref.path.startswith("memory://") and len(ref.companions) == 3
    assert all(c.startswith(ref.path[: -len(ref.source)]) for c in ref.companions)
    assert {c.rsplit("/", 2)[-2] for c in ref.companions} == {"rgb", "meta"}
    before = source_fingerprint(ref, REGISTRY)
    video = next(c for c in ref.companions if c.endswith(".mp4"))
    fs = fsspec.filesystem("memory")
    original = fs.cat_file(video)
    fs.pipe_file(video, original[:-1] + bytes([original[-1] ^ 1]))
    try:
        assert source_fingerprint(ref, REGISTRY) != before
    finally:
        fs.pipe_file(video, original)
    assert source_fingerprint(ref, REGISTRY) == before


def test_a_worker_fetches_the_log_with_its_companions_and_reads_it(remote_release, tmp_path):
    (ref,) = _refs(tmp_path)
    local = _local_source(ref, tmp_path / "work")
    assert Path(local.path).is_file() and all(Path(c).is_file() for c in local.companions)
    # The tree keeps the places relative to the source root: the reader finds the video and meta.
    assert Path(local.path).relative_to(tmp_path / "work" / "tree").as_posix() == ref.source
    result = ingest_log(local, REGISTRY.datasets, REGISTRY.embodiments)
    assert result.episodes.num_rows >= 1
    assert "unreadable" not in result.quarantine.column("reason").to_pylist()
