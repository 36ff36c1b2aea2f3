"""The preference-pair loader: exactly once over ranks x workers, seeded shuffle, exact resume."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from fleetdata.loaders.preferences import PreferenceLoader, PreferencePairs, rank_order
from fleetdata.pipeline.preferences.stage import write_pairs_parquet
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH
from fleetdata.schemas.validate import conform

FILE_ROWS = (13, 0, 10, 14)  # 37 pairs over four files, one empty


def _jpeg(value: int) -> bytes:
    img = np.full((IMAGE_HEIGHT, IMAGE_WIDTH, 3), value, np.uint8)
    img[:, :, 0] = 255 - value  # blue differs from red: RGB order is checked
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 100])[1].tobytes()


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory) -> Path:
    """A preferences folder of synthetic pairs; pair k has x_plus[0, 0] == k, h_plus == k % 7 and
    its first 1 + k % 20 waypoints of x+ valid."""
    root = tmp_path_factory.mktemp("prefs")
    frames = [_jpeg(20 * i) for i in range(11)]
    k = 0
    for f, n in enumerate(FILE_ROWS):
        ids = np.arange(k, k + n)
        x = np.zeros((n, 20, 3), np.float32)
        x[:, 0, 0] = ids
        x[:, 1:, 1] = 8.0  # beyond a 5 m scale: clipped when normalised
        table = pa.table(
            {
                "pair_id": [f"ep{f}_000_{i:06d}" for i in ids],
                "episode_id": [f"ep{f}"] * n,
                "tick": pa.array(ids, pa.int32()),
                "t_ns": pa.array(ids * 50_000_000, pa.int64()),
                "intervention_index": pa.array(np.zeros(n), pa.int32()),
                "robot_instance": ["r"] * n,
                "dataset_id": pa.array(np.zeros(n), pa.int16()),
                "embodiment_id": pa.array(np.zeros(n), pa.int16()),
                "x_plus_m": pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), 60),
                "x_plus_valid": pa.FixedSizeListArray.from_arrays(
                    pa.array((np.arange(20)[None] <= ids[:, None] % 20).reshape(-1)), 20
                ),
                "x_minus_m": pa.FixedSizeListArray.from_arrays(pa.array(-x.reshape(-1)), 60),
                "h_plus": pa.array(ids % 7, pa.int16()),
                "h_minus": pa.array(ids % 5, pa.int16()),
                "plan_age_ns": pa.array(np.zeros(n), pa.int64()),
                "context_frames": pa.array([frames] * n, pa.list_(pa.binary())),
            }
        )
        write_pairs_parquet(conform(table, "preference_pairs"), root / "pairs" / f"log{f}.parquet", 4)
        k += n
    return root


def _ids(batch) -> list[int]:
    return batch.x_plus[:, 0, 0].round().long().tolist()


def _run(loader: PreferenceLoader, stop_after: int | None = None) -> list[list[int]]:
    out = []
    for batch in loader:
        out.append(_ids(batch))
        if stop_after is not None and len(out) == stop_after:
            break
    return out


def test_samples_decode_to_the_contract(pairs_dir: Path):
    ds = PreferencePairs(pairs_dir)
    assert len(ds) == sum(FILE_ROWS) and ds.pair_ids[13] == "ep2_000_000013"
    obs, x_plus, x_plus_valid, x_minus, h_plus, h_minus = ds[15]
    assert obs.shape == (11, 3, IMAGE_HEIGHT, IMAGE_WIDTH) and obs.dtype == torch.uint8
    assert abs(int(obs[3, 0, 5, 5]) - 60) <= 2 and abs(int(obs[3, 2, 5, 5]) - 195) <= 2  # RGB, tick order
    assert x_plus.shape == x_minus.shape == (20, 3) and x_plus.dtype == torch.float32
    assert x_plus[0, 0] == 15 and torch.equal(x_minus, -x_plus)
    assert x_plus_valid.dtype == torch.bool and x_plus_valid.tolist() == [k <= 15 for k in range(20)]
    assert h_plus.dtype == torch.int64 and int(h_plus) == 15 % 7 and int(h_minus) == 15 % 5
    normed = PreferencePairs(pairs_dir, scale_m=5.0)[15].x_plus
    assert normed[0, 0] == 1.0 and normed[1, 1] == 1.0 and normed[2, 2] == 0.0
    # Batches stack the mask beside x+: [B, 20] bool, row for row.
    batch = next(iter(PreferenceLoader(ds, batch_size=5, shuffle=False)))
    assert batch.x_plus_valid.shape == (5, 20) and batch.x_plus_valid.dtype == torch.bool
    assert batch.x_plus_valid.sum(dim=1).tolist() == [1 + k for k in _ids(batch)]


def test_every_pair_exactly_once_over_two_ranks_and_two_workers(pairs_dir: Path):
    ds = PreferencePairs(pairs_dir)
    seen = []
    for rank in range(2):
        loader = PreferenceLoader(ds, batch_size=4, seed=11, rank=rank, world_size=2, num_workers=2)
        order, n_batches = loader.order().tolist(), len(loader)
        batches = _run(loader)
        flat = [i for b in batches for i in b]
        assert flat == order  # the seeded order, batches in order across workers
        assert len(batches) == n_batches and all(len(b) == 4 for b in batches[:-1])
        seen += flat
    assert sorted(seen) == list(range(len(ds)))
    # Shuffled, seeded, different per epoch.
    assert rank_order(len(ds), 11, 0, 0, 1).tolist() != list(range(len(ds)))
    assert np.array_equal(rank_order(len(ds), 11, 0, 0, 1), rank_order(len(ds), 11, 0, 0, 1))
    assert not np.array_equal(rank_order(len(ds), 11, 0, 0, 1), rank_order(len(ds), 11, 1, 0, 1))
    assert rank_order(len(ds), 11, 0, 0, 1, shuffle=False).tolist() == list(range(len(ds)))


@pytest.mark.parametrize("n", [7, 8, 9])
def test_drop_remainder_gives_every_rank_the_same_pairs_count(n: int):
    for world in (2, 3, 4):
        ranks = [rank_order(n, 3, 0, r, world, drop_remainder=True) for r in range(world)]
        flat = np.concatenate(ranks)
        assert {len(r) for r in ranks} == {n // world} and len(set(flat.tolist())) == len(flat) == n - n % world
    # Other pairs sit out in another epoch (a new permutation); without the flag, none sits out.
    left = [
        set(range(n)) - set(np.concatenate([rank_order(n, 3, e, r, 2, drop_remainder=True) for r in range(2)]).tolist())
        for e in range(6)
    ]
    assert n % 2 == 0 or len(set().union(*left)) > 1
    assert sorted(np.concatenate([rank_order(n, 3, 0, r, 2) for r in range(2)]).tolist()) == list(range(n))


@pytest.mark.parametrize("num_workers", [0, 2])
def test_resume_mid_epoch_equals_uninterrupted(pairs_dir: Path, num_workers: int):
    def loader() -> PreferenceLoader:
        return PreferenceLoader(
            PreferencePairs(pairs_dir), batch_size=3, seed=5, rank=1, world_size=2, num_workers=num_workers
        )

    straight = loader()
    epochs = [_run(straight), _run(straight)]
    assert straight.epoch == 2 and epochs[0] != epochs[1]

    first = loader()
    head = _run(first, stop_after=2)
    state = first.state_dict()
    assert state["consumed"] == 6 and state["epoch"] == 0
    resumed = loader()
    resumed.load_state_dict(state)
    assert head + _run(resumed) == epochs[0]
    assert _run(resumed) == epochs[1]  # and the next epoch is the same as well
    # Iterating again after a break continues where it stopped, in the same loader.
    again = loader()
    part = _run(again, stop_after=1)
    assert part + _run(again) == epochs[0]


def test_resume_state_must_fit(pairs_dir: Path):
    ds = PreferencePairs(pairs_dir)
    state = PreferenceLoader(ds, seed=1, rank=0, world_size=2).state_dict()
    for other in (
        dict(seed=2, rank=0, world_size=2),
        dict(seed=1, rank=1, world_size=2),
        dict(seed=1, rank=0, world_size=4),
        dict(seed=1, rank=0, world_size=2, drop_remainder=True),
    ):
        with pytest.raises(ValueError, match="resume state"):
            PreferenceLoader(ds, **other).load_state_dict(state)
    fewer = PreferencePairs(sorted((pairs_dir / "pairs").glob("*.parquet"))[:2])
    with pytest.raises(ValueError, match="data"):
        PreferenceLoader(fewer, seed=1, rank=0, world_size=2).load_state_dict(state)
    with pytest.raises(ValueError, match="consumed"):
        PreferenceLoader(ds, seed=1, rank=0, world_size=2).load_state_dict(state | {"consumed": 10**6})
    with pytest.raises(ValueError, match="does not support"):
        PreferenceLoader(ds, shuffle=True, drop_last=True)
    with pytest.raises(ValueError, match="rank"):
        PreferenceLoader(ds, rank=2, world_size=2)


def test_pairs_without_frames_are_a_clear_error(pairs_dir: Path, tmp_path: Path):
    table = pq.read_table(pairs_dir / "pairs" / "log0.parquet")
    table = table.set_column(
        table.schema.get_field_index("context_frames"),
        "context_frames",
        pa.array([[]] * table.num_rows, pa.list_(pa.binary())),
    )
    write_pairs_parquet(conform(table, "preference_pairs"), tmp_path / "pairs" / "x.parquet")
    with pytest.raises(ValueError, match="0 context frames"):
        PreferencePairs(tmp_path)[0]
