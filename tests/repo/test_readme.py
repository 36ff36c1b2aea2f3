"""Every code example in the README runs: Python blocks execute against a small real build (shards
written by the shards stage), YAML blocks that are build specs load and resolve their registry."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from fleetdata.dags.spec import load_spec
from fleetdata.pipeline.sample_data.synthetic_shards import SyntheticEpisode, episode_id, write_synthetic
from fleetdata.pipeline.shards.stage import write_shards
from tests.repo_packages import REPO

README = REPO / "README.md"


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(), flags=re.S)


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("readme_build")
    write_synthetic(root, [SyntheticEpisode(episode_id(5, i), 120, i % 2, 0) for i in range(4)], seed=5)
    write_shards(root / "frames", root / "samples", root, "train", chunk_targets=8)
    return root


def test_the_readme_has_python_and_yaml_examples():
    assert _blocks("python") and _blocks("yaml")


@pytest.mark.parametrize("index", range(len(_blocks("python"))))
def test_python_example_runs(index, build: Path, monkeypatch):
    monkeypatch.chdir(build.parent)
    (build.parent / "build").mkdir(exist_ok=True)
    demo = build.parent / "build" / "demo"
    if not demo.exists():
        demo.symlink_to(build)
    scope: dict = {}
    exec(compile(_blocks("python")[index], f"README.md python block {index}", "exec"), scope)  # noqa: S102


@pytest.mark.parametrize("index", range(len(_blocks("yaml"))))
def test_yaml_example_is_a_valid_spec(index, tmp_path: Path):
    text = _blocks("yaml")[index]
    doc = yaml.safe_load(text)
    assert isinstance(doc, dict)
    if "sources" in doc:
        path = tmp_path / "spec.yaml"
        path.write_text(text)
        spec = load_spec(path)
        assert spec.sources
