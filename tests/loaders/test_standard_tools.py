"""The shards open with the standard tools as they are: a split folder holds shards only (its
index lies in ``shards/``), so pyarrow.dataset, polars.scan_parquet and Hugging Face datasets
read it with no workaround; the README's one-liner turns chunk rows into one row per sample; and
the loaders find the index from a build root, a format folder or a split folder."""

from __future__ import annotations

import numpy as np
import polars as pl
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest

from fleetdata.loaders.index import ShardIndexError, load_index
from fleetdata.pipeline.sample_data.synthetic_shards import SyntheticEpisode, episode_id, write_synthetic
from fleetdata.pipeline.shards.stage import write_shards
from fleetdata.schemas import layout
from fleetdata.schemas.tables import HORIZON_WAYPOINTS

# The per-target list columns of a chunk row (schemas.tables.CHUNKS), in the README's one-liner.
PER_TARGET = [
    "target_ticks",
    "traj_m",
    "traj_norm",
    "vo",
    "context_distinct_frames",
    "goal_xy_m",
    "goal_source",
    "stationary",
    "reversing",
    "near_intervention",
    "clipped",
    "anchor_id",
]


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """A build root with train shards of three synthetic episodes, and their samples."""
    root = tmp_path_factory.mktemp("tools")
    episodes = [SyntheticEpisode(episode_id(3, i), 130 + 10 * i, i % 2, i % 2) for i in range(3)]
    write_synthetic(root, episodes, seed=3)
    write_shards(root / "frames", root / "samples", root, "train", chunk_targets=16, shard_bytes=400_000)
    return root


def _samples(root) -> pl.DataFrame:
    return pl.read_parquet(root / "samples").sort("episode_id", "tick")


def test_the_split_folder_holds_shards_only(build):
    folder = build / layout.SHARDS.format(fmt="parquet", split="train")
    names = sorted(p.name for p in folder.iterdir())
    assert len(names) > 1 and all(n.startswith("part-") and n.endswith(".parquet") for n in names)
    assert (build / layout.SHARD_INDEX.format(fmt="parquet", split="train")).is_file()


def test_pyarrow_polars_and_datasets_read_the_split_folder(build):
    import datasets

    folder = build / layout.SHARDS.format(fmt="parquet", split="train")
    chunks = sum(pq.ParquetFile(p).metadata.num_rows for p in folder.iterdir())
    assert pads.dataset(folder).count_rows() == chunks
    assert pl.scan_parquet(folder).select(pl.len()).collect().item() == chunks
    assert pl.scan_parquet(build / "parquet").select(pl.len()).collect().item() == chunks  # the format folder too
    loaded = datasets.load_dataset("parquet", data_dir=str(folder), split="train")
    assert loaded.num_rows == chunks and "target_ticks" in loaded.column_names


def test_the_readme_one_liner_gives_one_row_per_sample(build):
    folder = build / layout.SHARDS.format(fmt="parquet", split="train")
    per_sample = pl.scan_parquet(folder).drop("frames").explode(PER_TARGET).collect()
    want = _samples(build)
    got = per_sample.sort("episode_id", "target_ticks")
    assert got.height == want.height
    assert got["target_ticks"].to_list() == want["tick"].to_list()
    traj = np.asarray(got["traj_m"].to_list(), np.float32)
    assert traj.shape == (want.height, HORIZON_WAYPOINTS * 3)
    np.testing.assert_array_equal(traj, np.asarray(want["traj_m"].to_list(), np.float32))


@pytest.mark.parametrize("where", [".", "parquet", "parquet/train"])
def test_the_loaders_find_the_index_from_any_level(build, where):
    index = load_index(str(build / where), "train", fmt="parquet")
    whole = load_index(str(build), "train", fmt="parquet")
    assert [s.url for s in index.shards] == [s.url for s in whole.shards]
    assert index.n_samples == _samples(build).height


def test_a_folder_without_an_index_names_where_it_looked(build, tmp_path):
    with pytest.raises(ShardIndexError, match=r"shards/parquet/val\.index\.json"):
        load_index(str(build / "parquet"), "val", fmt="parquet")
    with pytest.raises(ShardIndexError, match="no shard index"):
        load_index(str(tmp_path), "train")
