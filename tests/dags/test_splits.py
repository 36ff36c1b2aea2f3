"""Episode splits: a seeded hash of the episode id puts each episode in exactly one of train, val,
eval and test, in the configured shares; an episode's split depends on its id alone (adding data
moves none), and growing the eval share takes episodes from train only. A spec may fix a split
instead: a source's ``split``, its official ``split_list``, or a dataset's ``split``."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from fleetdata.dags.fingerprints import source_fingerprint
from fleetdata.dags.spec import SpecError, load_spec, resolve_sources
from fleetdata.pipeline.ingest.stage import SplitConfig, episode_id, ingest_log, split_of
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.tables import SPLITS
from tests.builds import source_ref, write_spec

IDS = [episode_id("fleet", f"fleet/robot-{i % 7}/log_{i:05d}", i % 3) for i in range(20_000)]


def test_shares_follow_the_config():
    cfg = SplitConfig(seed=4, val=0.1, test=0.15, eval=0.2)
    counts = Counter(split_of(e, cfg) for e in IDS)
    assert set(counts) == set(SPLITS)
    for split, share in {"val": 0.1, "test": 0.15, "eval": 0.2, "train": 0.55}.items():
        assert counts[split] / len(IDS) == pytest.approx(share, abs=0.012)  # 4 sigma at n = 20,000


def test_a_split_depends_on_the_episode_alone_and_eval_grows_from_train_only():
    small, large = SplitConfig(seed=1, eval=0.1), SplitConfig(seed=1, eval=0.25)
    before = {e: split_of(e, small) for e in IDS}
    assert {e: split_of(e, small) for e in reversed(IDS)} == before  # order and company do not matter
    moved = {(before[e], split_of(e, large)) for e in IDS if split_of(e, large) != before[e]}
    assert moved == {("train", "eval")}
    assert {e: split_of(e, SplitConfig(seed=2, eval=0.1)) for e in IDS} != before  # the seed reshuffles


@pytest.mark.parametrize("shares", [{"eval": -0.1}, {"eval": 1.5}, {"val": 0.5, "test": 0.3, "eval": 0.3}])
def test_impossible_shares_are_refused(shares):
    with pytest.raises(ValueError, match="split shares"):
        SplitConfig(**shares)


# Splits a spec gives: a source's `split`, its `split_list` (official lists), a dataset's `split`.


@pytest.fixture
def logs(tmp_path: Path) -> Path:
    """Empty stand-ins for logs: resolving a spec's sources opens none of them."""
    for rel in ("scand/jackal_000.bag", "scand/spot_000.bag", "scand/spot_001.bag", "sacson/a.bag"):
        (tmp_path / "logs" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "logs" / rel).write_bytes(b"")
    return tmp_path / "logs"


def test_a_source_a_split_list_and_a_dataset_fix_their_splits(logs: Path, tmp_path: Path):
    (tmp_path / "official").mkdir()
    (tmp_path / "official/spot.yaml").write_text(
        yaml.safe_dump({"train": ["scand/spot_000.bag", "scand/not_here.bag"], "test": ["scand/spot_001.bag"]})
    )
    sacson = packaged_registry().document()["datasets"]["sacson"]
    sources = [
        {"dataset": "scand_jackal", "root": str(logs), "glob": "scand/jackal_*.bag", "split": "eval"},
        {"dataset": "scand_spot", "root": str(logs), "glob": "scand/spot_*.bag", "split_list": "official/spot.yaml"},
        {"dataset": "sacson", "root": str(logs), "glob": "sacson/*.bag"},
        {"dataset": "sacson", "root": str(logs), "glob": "sacson/*.bag", "split": "val"},  # the source's wins
    ]
    spec = load_spec(write_spec(tmp_path, sources=sources, datasets={"sacson": {**sacson, "split": "train"}}))
    assert [(r.source, r.split) for r in resolve_sources(spec)] == [
        ("scand/jackal_000.bag", "eval"),
        ("scand/spot_000.bag", "train"),
        ("scand/spot_001.bag", "test"),  # an identity of the list that matches no log is ignored
        ("sacson/a.bag", "train"),
        ("sacson/a.bag", "val"),
    ]
    # Without any, the seeded hash decides (split None), as before.
    [plain] = resolve_sources(load_spec(write_spec(tmp_path, sources=sources[2:3])))
    assert plain.split is None


def test_a_given_split_keys_the_source_and_labels_every_episode(sample_dir: Path):
    """A changed split re-runs the source's tasks (its fingerprint changes) and only then; the
    ingest writes the split into every episode, byte-identically run after run."""
    registry = packaged_registry()
    ref = source_ref(sample_dir, "scand/jackal_000.bag")
    content = {str(loc): "0" * 64 for loc in (ref.path, ref.calibration)}
    keys = {s: source_fingerprint(replace(ref, split=s), registry, content) for s in (None, "train", "eval")}
    assert len(set(keys.values())) == 3
    assert keys["eval"] == source_fingerprint(replace(ref, split="eval"), registry, content)
    fixed = ingest_log(replace(ref, split="test"), registry.datasets, registry.embodiments)
    assert fixed.episodes.num_rows and set(fixed.episodes.column("split").to_pylist()) == {"test"}
    again = ingest_log(replace(ref, split="test"), registry.datasets, registry.embodiments)
    assert again.episodes.equals(fixed.episodes)


@pytest.mark.parametrize(
    "entry, split_list, names",
    [
        ({"split": "trian"}, None, "sources[0] split 'trian' is not a split"),
        ({"split": "eval", "split_list": "l.yaml"}, {"eval": []}, "both split and split_list"),
        ({"split_list": "l.yaml"}, {"training": ["scand/spot_000.bag"]}, "l.yaml: key 'training' is not a split"),
        ({"split_list": "l.yaml"}, {"train": "scand/spot_000.bag"}, "l.yaml: train must be a list"),
        ({"split_list": "l.yaml"}, {"train": ["scand/spot_000.bag"], "test": ["scand/spot_000.bag"]}, "in both"),
        ({"split_list": "l.yaml"}, ["scand/spot_000.bag"], "l.yaml: a split list maps split names"),
        ({"split_list": "missing.yaml"}, None, "missing.yaml"),
        ({"split_list": "l.yaml"}, {"train": ["scand/spot_000.bag"]}, "1 log(s) the glob matches are not in"),
    ],
)
def test_a_bad_split_is_one_spec_error_naming_it(logs: Path, tmp_path: Path, entry, split_list, names):
    if split_list is not None:
        (tmp_path / "l.yaml").write_text(yaml.safe_dump(split_list))
    source = {"dataset": "scand_spot", "root": str(logs), "glob": "scand/spot_*.bag", **entry}
    with pytest.raises(SpecError) as exc:
        resolve_sources(load_spec(write_spec(tmp_path, sources=[source])))
    assert names in str(exc.value) and "\n" not in str(exc.value)


def test_a_dataset_split_that_is_no_split_is_a_registry_error(logs: Path, tmp_path: Path):
    sacson = {**packaged_registry().document()["datasets"]["sacson"], "split": "holdout"}
    source = {"dataset": "sacson", "root": str(logs), "glob": "sacson/*.bag"}
    with pytest.raises(SpecError, match="dataset 'sacson': split 'holdout' is not a split"):
        load_spec(write_spec(tmp_path, sources=[source], datasets={"sacson": sacson}))
