"""Shared fixtures: one small sample-data set per test session (reduced resolution, 20 s logs)."""

from pathlib import Path

import pytest

from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate

SMALL = dict(seed=3, minutes=0.34, width=320, height=180)


@pytest.fixture(scope="session")
def sample_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sample")
    generate(SampleDataConfig(out=out, **SMALL), progress=False)
    return out


@pytest.fixture(scope="session")
def sample_manifest(sample_dir: Path) -> dict:
    import json

    return json.loads((sample_dir / "manifest.json").read_text())
