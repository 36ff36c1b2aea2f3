"""The pretraining mixture: every packaged dataset, from its own release layout, in one build.

``dags/specs/mixture.yaml`` names a source of every dataset in the registry, ``make mixture``
generates a sample of every one of them, and one build of them all validates with samples of
every dataset in its shards, a report naming each, and views that see their images."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fleetdata.dags.manifest import validate_build
from fleetdata.dags.runner import run_build
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate, plan_logs
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.view import views_from_document
from tests.repo_packages import REPO

ROOT = REPO
SPEC = ROOT / "dags/specs/mixture.yaml"
REGISTRY = packaged_registry()


def _make_datasets() -> list[str]:
    """What `make mixture` asks `fleetdata sample-data --only` for."""
    (line,) = re.findall(r"^MIXTURE_DATASETS := (.+)$", (ROOT / "Makefile").read_text(), flags=re.M)
    return line.split()


def test_the_mixture_names_every_packaged_dataset():
    spec = load_spec(SPEC)
    assert sorted({s.dataset for s in spec.sources}) == sorted(REGISTRY.datasets)
    planned = plan_logs(SampleDataConfig(out=Path("unused"), datasets=tuple(_make_datasets())))
    assert sorted({job.spec.dataset for job in planned}) == sorted(REGISTRY.datasets)


@pytest.fixture(scope="module")
def mixture(tmp_path_factory) -> tuple[Path, Path]:
    data = tmp_path_factory.mktemp("mixture")
    cfg = SampleDataConfig(out=data, seed=5, minutes=0.34, width=320, height=180, datasets=tuple(_make_datasets()))
    generate(cfg, progress=False)
    build = data.parent / f"{data.name}_build"
    report = run_build(SPEC, build, workers=2, progress=False, root=data)
    assert not report.failed
    return data, build


def test_every_source_of_the_spec_finds_its_sample(mixture):
    data, _ = mixture
    refs = resolve_sources(load_spec(SPEC, data))
    assert sorted({r.dataset for r in refs}) == sorted(REGISTRY.datasets)


def test_one_build_holds_every_dataset_and_validates(mixture):
    _, build = mixture
    assert validate_build(build) == []
    ids = set()
    for part in (build / "parquet").rglob("*.parquet"):
        ids |= set(pq.read_table(part, columns=["dataset_id"]).column("dataset_id").to_pylist())
    assert ids == {d.id for d in REGISTRY.datasets.values()}
    samples = pq.read_table(build / "samples").to_pandas()
    rates = samples.groupby("dataset_id")[["camera_rate_hz", "odom_rate_hz"]].median()
    navsim = REGISTRY.datasets["navsim"].id
    assert rates.loc[navsim].tolist() == pytest.approx([2.0, 2.0], rel=0.01)
    norm = json.loads((build / "stats" / "normalization.json").read_text())
    assert set(REGISTRY.datasets) <= set(json.dumps(norm).replace('"', " ").split())
    html = (build / "report" / "index.html").read_text()
    for name in (*REGISTRY.datasets, *{d.embodiment for d in REGISTRY.datasets.values()}):
        assert name in html


def test_every_dataset_view_sees_its_image(mixture):
    """The packaged mounts and view pitches keep each dataset's 352x128 view on its image: no black
    band from a view that looks past the frame's edge or a fisheye's lens circle."""
    _, build = mixture
    episodes = pq.read_table(build / "episodes.parquet", columns=["episode_id", "dataset"]).to_pydict()
    dataset_of = dict(zip(episodes["episode_id"], episodes["dataset"]))
    coverage: dict[str, float] = {}
    for doc in (build / "video").glob("*/views.json"):
        for ep, view in views_from_document(json.loads(doc.read_text()), str(doc)).items():
            coverage[dataset_of[ep]] = min(coverage.get(dataset_of[ep], 1.0), view.coverage)
    assert sorted(coverage) == sorted(REGISTRY.datasets)
    assert min(coverage.values()) >= 0.98, coverage
    # so the default params.video.min_view_coverage (0.9) drops none of them
    reasons = set(pq.read_table(build / "quarantine.parquet", columns=["reason"]).column("reason").to_pylist())
    assert "low_view_coverage" not in reasons, reasons
