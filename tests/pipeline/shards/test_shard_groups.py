"""Shards per group: one worker and several give the same bytes, adding a log re-writes only its
group's shards and the indexes, and the merged index is every group's shards in group order."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fleetdata.dags.runner import run_build
from fleetdata.loaders.index import load_index
from fleetdata.pipeline.ingest.stage import SplitConfig, split_of
from fleetdata.schemas import layout

GROUPS = 3  # fewer groups than sources: a group holds several sources


def _params(seed: int) -> dict:
    """The demo spec's params with split seed ``seed`` and GROUPS shard groups."""
    return {"split": {"seed": seed}, "shards": {"groups": GROUPS}}


def _files(root: Path, *folders: str) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for folder in folders
        for p in sorted((root / folder).rglob("*"))
        if p.is_file()
    }


def _held_out_log(tiny_build) -> tuple[int, str, str]:
    """(a split seed, a log, its dataset) such that every episode of that log is held out of
    train under the seed while its dataset keeps train episodes: adding that log changes no
    scale and no anchor, so only its own group may re-run."""
    _, probe, report = tiny_build(params=_params(0), workers=1, until="episodes")
    assert not report.failed
    episodes = pq.read_table(probe / layout.EPISODES, columns=["episode_id", "dataset", "source"]).to_pylist()
    for seed in range(200):
        split = {e["episode_id"]: split_of(e["episode_id"], SplitConfig(seed=seed)) for e in episodes}
        for e in episodes:
            mine = [x for x in episodes if x["source"] == e["source"]]
            others = [x for x in episodes if x["dataset"] == e["dataset"] and x["source"] != e["source"]]
            if all(split[x["episode_id"]] != "train" for x in mine) and any(
                split[x["episode_id"]] == "train" for x in others
            ):
                return seed, e["source"], e["dataset"]
    pytest.fail("no split seed holds a whole log out of train")


def test_groups_on_several_workers_and_an_added_log_match_one_worker(sample_dir: Path, tmp_path: Path, tiny_build):
    seed, log, dataset = _held_out_log(tiny_build)
    assert not tiny_build(params=_params(seed), out=tmp_path / "one", workers=1).report.failed

    # The same logs less one, on three worker processes; then the log comes back.
    root = tmp_path / "logs"
    shutil.copytree(sample_dir, root)
    (root / log).rename(tmp_path / "held")
    spec, _, first = tiny_build(root=root, params=_params(seed), out=tmp_path / "three", workers=3)
    assert not first.failed
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "three").glob("*/*/*-*") if p.suffix in (".parquet", ".tar")}
    (tmp_path / "held").rename(root / log)
    grown = run_build(spec, tmp_path / "three", workers=3, progress=False)
    assert not grown.failed

    ran = {r.stage: [] for r in grown.results}
    for r in grown.results:
        if not r.skipped:
            ran[r.stage].append(r)
    group = layout.group_name(layout.shard_group(dataset, log, GROUPS))
    assert [r.label for r in ran["shard_groups"]] == [f"group {group}"]
    assert len([r for r in grown.results if r.stage == "shard_groups"]) > 1
    assert len(ran["shards"]) == 1 and not ran["samples"][1:]  # the new log's samples only
    for path, mtime_ns in before.items():
        if f"-{group}-" not in path.name:
            assert path.stat().st_mtime_ns == mtime_ns, f"{path} was re-written"

    # Several workers, incrementally, give the shards, anchors and report data one worker gives
    # from scratch. Not the record of the scales' history: the grown build's scales were frozen
    # by its first run (stats/normalization.json says so, and the report's scales table with it).
    # From scratch, one worker and several give the same manifest: tests/dags/test_dag.py.
    one, three = tmp_path / "one", tmp_path / "three"
    folders = ("parquet", "wds", "shards", "anchors", "samples", "frames")
    assert _files(one, *folders) == _files(three, *folders)

    def report(root: Path) -> dict[str, bytes]:
        files = _files(root, "report")
        return {n: b for n, b in files.items() if n.endswith(".csv") and "normalisation" not in n}

    assert report(one) and report(one) == report(three)


def test_the_merged_index_is_the_groups_shards_in_group_order(tiny_build):
    _, out, report = tiny_build(params=_params(11), until="shards")
    assert not report.failed
    groups = sorted(r.payload["group"] for r in report.results if r.stage == "shard_groups")
    assert len(groups) > 1
    assignment = pq.read_table(out / layout.ANCHOR_ASSIGNMENT).to_pylist()
    nearest = {(a["episode_id"], a["tick"]): a["anchor_id"] for a in assignment}
    for fmt in ("parquet", "wds"):
        for split in ("train", "val", "eval", "test"):
            merged = json.loads((out / layout.SHARD_INDEX.format(fmt=fmt, split=split)).read_text())
            parts = [
                json.loads(
                    (
                        out / layout.SHARD_GROUP_INDEX.format(group=layout.group_name(g), fmt=fmt, split=split)
                    ).read_text()
                )
                for g in groups
            ]
            assert merged["shards"] == [s for p in parts for s in p["shards"]]
            names = [s["name"] for s in merged["shards"]]
            assert names == sorted(names) and len(set(names)) == len(names)
    # Every train target carries the nearest anchor the anchors stage recorded for it.
    index = load_index(str(out), "train", "parquet")
    assert index.n_samples > 0
    seen = 0
    for shard in sorted((out / "parquet/train").glob("*.parquet")):
        for row in pq.read_table(shard, columns=["chunk_id", "target_ticks", "anchor_id"]).to_pylist():
            episode_id = row["chunk_id"].rsplit("_", 1)[0]
            for tick, anchor in zip(row["target_ticks"], row["anchor_id"]):
                assert anchor == nearest[(episode_id, tick)]
                seen += 1
    assert seen == index.n_samples
