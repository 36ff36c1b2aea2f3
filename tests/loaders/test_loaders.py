"""Streaming loader: exactly-once across ranks and workers, exact resume, mixing, faults, exact tensors."""

from __future__ import annotations

import json
import runpy
import shutil
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetdata.loaders import ChunkSamples, MixConfig, ResumableLoader, ShardReadError, ShardStream, StreamConfig
from fleetdata.loaders.index import ChunkIndex, ShardRef
from fleetdata.loaders.plan import epoch_plan
from fleetdata.pipeline.sample_data.synthetic_shards import SyntheticEpisode, episode_id, write_synthetic
from fleetdata.pipeline.shards.stage import write_shards
from tests.repo_packages import REPO

FORMATS = ("wds", "parquet")
# (dataset_id, embodiment_id) per episode: datasets 0, 1, 2; embodiments 0, 1.
GROUPS = [(0, 0), (1, 1), (2, 1), (0, 0), (1, 1), (2, 1)]


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Single-threaded torch in the test process, so it does not fight its own DataLoader workers."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("loader_build")
    # Targets t = 10 .. n_ticks - 82 per episode; episode 2 loses frame 15, so its targets 15..25 go.
    episodes = [
        SyntheticEpisode(episode_id(11, i), 105 + 5 * i, d, e, missing_ticks=(15,) if i == 2 else ())
        for i, (d, e) in enumerate(GROUPS)
    ]
    write_synthetic(root, episodes, seed=11)
    report = write_shards(root / "frames", root / "samples", root, "train", chunk_targets=8, shard_bytes=600_000)
    assert len(report.shards) >= 8 and report.n_excluded == 11
    return root


def _truth_of(root: Path) -> dict:
    """(episode_id, tick) -> source labels and the JPEGs of its context ticks t-10·s, …, t (s: its
    context_stride), for every target the shards keep (every frame of t-10·s..t there)."""
    out = {}
    for path in sorted((root / "samples").glob("*.parquet")):
        frames = pq.read_table(root / "frames" / path.name)
        jpeg = dict(zip(frames.column("tick").to_pylist(), frames.column("jpeg").to_pylist()))
        for row in pq.read_table(path).to_pylist():
            t, s = row["tick"], row["context_stride"]
            if all(k in jpeg for k in range(t - 10 * s, t + 1)):
                out[(row["episode_id"], t)] = row | {"jpegs": [jpeg[k] for k in range(t - 10 * s, t + 1, s)]}
    return out


@pytest.fixture(scope="module")
def truth(build) -> dict:
    return _truth_of(build)


@pytest.fixture(scope="module")
def strided_build(tmp_path_factory) -> Path:
    """Episodes at context strides 3, 2 and 1 in one split; the stride-3 one loses frame 70, so its
    targets 70..100 go (the chunks hold every tick from 30 before a target)."""
    root = tmp_path_factory.mktemp("strided_build")
    episodes = [
        SyntheticEpisode(episode_id(12, 0), 200, 0, 0, missing_ticks=(70,), context_stride=3),
        SyntheticEpisode(episode_id(12, 1), 130, 1, 1, context_stride=2),
        SyntheticEpisode(episode_id(12, 2), 110, 2, 1),
    ]
    write_synthetic(root, episodes, seed=12)
    report = write_shards(root / "frames", root / "samples", root, "train", chunk_targets=8, shard_bytes=600_000)
    assert len(report.shards) >= 4 and report.n_excluded == 100 - 70 + 1
    return root


def _keys(batches) -> list[tuple[str, int]]:
    return [(e, int(t)) for b in batches for e, t in zip(b["episode_id"], b["tick"])]


def _bits(a) -> np.ndarray:
    return np.asarray(a, np.float32).reshape(-1).view(np.uint32)


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_sample_exactly_once_with_2_ranks_x_2_workers(build, truth, fmt):
    per_rank = []
    for rank in range(2):
        stream = ShardStream(str(build), fmt=fmt, rank=rank, world_size=2, config=StreamConfig(seed=3, buffer_chunks=4))
        loader = ResumableLoader(stream, batch_size=4, num_workers=2)
        per_rank.append(_keys(loader))
        assert loader.epoch == 1 and loader.skipped == 0
    seen = Counter(per_rank[0] + per_rank[1])
    assert set(seen) == set(truth) and set(seen.values()) == {1}
    assert abs(len(per_rank[0]) - len(per_rank[1])) <= 2  # at most one sample per worker slot


def test_epochs_reshuffle_and_an_unshuffled_stream_is_in_index_order(build, truth):
    stream = ShardStream(str(build), config=StreamConfig(seed=5))
    e0, e1 = [(s["episode_id"], int(s["tick"])) for s in stream], [(s["episode_id"], int(s["tick"])) for s in stream]
    assert stream.epoch == 2 and e0 != e1 and sorted(e0) == sorted(e1) == sorted(truth)
    ordered = [(s["episode_id"], int(s["tick"])) for s in ShardStream(str(build), config=StreamConfig(shuffle=False))]
    assert ordered == [(s["episode_id"], int(s["tick"])) for s in ChunkSamples(str(build), "train", fmt="wds")]


@pytest.mark.parametrize("transport,stop_after", [("chunks", 3), ("batches", 5), ("samples", 8)])
def test_resumed_loader_continues_exactly_as_the_uninterrupted_one(build, transport, stop_after):
    def loader():
        return ResumableLoader(
            ShardStream(str(build), config=StreamConfig(seed=9, buffer_chunks=3)),
            batch_size=6,
            num_workers=2,
            transport=transport,
        )

    full = loader()
    uninterrupted = _keys(full) + _keys(full)  # two epochs
    first = loader()
    head = []
    for i, batch in enumerate(first):
        head.append(batch)
        if i + 1 == stop_after:
            break
    state = json.loads(json.dumps(first.state_dict()))  # a checkpoint survives serialisation
    resumed = loader()
    resumed.load_state_dict(state)
    rest = _keys(resumed) + _keys(resumed)
    assert _keys(head) + rest == uninterrupted


def test_resume_in_process_and_with_mixing(build):
    cfg = StreamConfig(seed=2, mix=MixConfig("dataset", {0: 1.0, 2: 3.0}, samples_per_epoch=200))
    whole = [(s["episode_id"], int(s["tick"])) for s in ShardStream(str(build), config=cfg)]
    assert len(whole) == 200
    part = ShardStream(str(build), config=cfg)
    it = iter(part)
    head = [next(it) for _ in range(77)]  # past the end of dataset 0's first group-epoch
    state = part.state_dict()
    again = ShardStream(str(build), config=cfg)
    again.load_state_dict(state)
    assert [(s["episode_id"], int(s["tick"])) for s in head + list(again)] == whole


def test_resume_state_must_fit(build):
    a = ResumableLoader(ShardStream(str(build), rank=0, world_size=2), batch_size=4)
    next(iter(a))
    state = a.state_dict()
    with pytest.raises(ValueError, match="world_size"):
        ShardStream(str(build), rank=0, world_size=3).load_state_dict(state)
    with pytest.raises(ValueError, match="plan"):
        ShardStream(str(build), rank=0, world_size=2, config=StreamConfig(seed=1)).load_state_dict(state)
    with pytest.raises(ValueError, match="same num_workers"):
        ResumableLoader(ShardStream(str(build), rank=0, world_size=2), batch_size=4, num_workers=2).load_state_dict(
            state
        )


def _fake_index(n_targets: list[int], shards: int, groups: list[int]) -> ChunkIndex:
    n = len(n_targets)
    z = np.zeros(n, np.int64)
    shard = np.arange(n) % shards
    return ChunkIndex(
        tuple(ShardRef(f"s{i}", "wds", "0", 0) for i in range(shards)),
        shard.astype(np.int32),
        z.astype(np.int32),
        np.asarray(n_targets, np.int32),
        np.asarray(groups, np.int16),
        np.asarray(groups, np.int16),
        z,
        z,
        z,
    )


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.integers(1, 12), min_size=1, max_size=40),
    st.integers(1, 4),
    st.integers(1, 3),
    st.integers(1, 5),
    st.booleans(),
    st.integers(0, 1000),
)
def test_plans_partition_each_epoch_and_hold_at_most_the_pool(n_targets, shards, world, workers, drop, seed):
    index = _fake_index(n_targets, shards, [0] * len(n_targets))
    cfg = StreamConfig(seed=seed, buffer_chunks=3, drop_remainder=drop)
    slots = world * workers
    seen = Counter()
    lengths = []
    for slot in range(slots):
        plan = epoch_plan(index, cfg, 4, slot, slots)
        lengths.append(len(plan))
        chunk = plan.visit_chunk[plan.visit]
        seen.update(zip(chunk.tolist(), plan.target.tolist()))
        last = {v: i for i, v in enumerate(plan.visit.tolist())}
        first = {}
        for i, v in enumerate(plan.visit.tolist()):
            first.setdefault(v, i)
        live = max((sum(first[v] <= i <= last[v] for v in first) for i in range(len(plan))), default=0)
        assert live <= 3
    everything = {(c, t) for c, n in enumerate(n_targets) for t in range(n)}
    assert set(seen.values()) <= {1} and set(seen) <= everything
    if drop:
        assert len(set(lengths)) == 1 and sum(n_targets) - len(seen) < slots
    else:
        assert set(seen) == everything and max(lengths) - min(lengths) <= 1


@pytest.mark.parametrize("by,weights", [("dataset", {0: 0.6, 1: 0.3, 2: 0.1}), ("embodiment", {0: 0.25, 1: 0.75})])
def test_mixing_weights_are_met_within_sampling_error(build, by, weights):
    stream = ShardStream(str(build), config=StreamConfig(seed=4, mix=MixConfig(by, weights, samples_per_epoch=20_000)))
    group = stream.index.dataset_id if by == "dataset" else stream.index.embodiment_id
    counts = Counter()
    for slot in range(4):  # 2 ranks x 2 workers
        plan = epoch_plan(stream.index, stream.config, 1, slot, 4)
        counts.update(group[plan.visit_chunk[plan.visit]].tolist())
    n = sum(counts.values())
    assert n == 20_000
    for g, w in weights.items():
        p = w / sum(weights.values())
        assert abs(counts[g] / n - p) < 4 * np.sqrt(p * (1 - p) / n), (g, counts)
    # The samples actually yielded carry the planned group.
    got = Counter(int(s[f"{by}_id"]) for _, s in zip(range(150), stream))
    assert set(got) == set(weights)


def test_mixing_names_unknown_groups(build):
    with pytest.raises(ValueError, match=r"absent from the data"):
        list(ShardStream(str(build), config=StreamConfig(mix=MixConfig("dataset", {7: 1.0}))))


def _check_sample(sample: dict, truth: dict) -> None:
    row = truth[(sample["episode_id"], int(sample["tick"]))]
    for key, name in (("traj", "traj_norm"), ("traj_m", "traj_m"), ("vo", "vo"), ("goal", "goal_xy_m")):
        assert np.array_equal(_bits(sample[key].cpu().numpy()), _bits(row[name])), key
    assert _bits(sample["scale"].cpu().numpy()).tolist() == _bits(row["scale_m"]).tolist()
    assert int(sample["anchor_id"]) == (-1 if row["anchor_id"] is None else row["anchor_id"])
    assert bool(sample["anchor_mask"]) == (row["anchor_id"] is not None)
    assert bool(sample["goal_gps"]) == (row["goal_source"] == "gps")
    for flag in ("stationary", "reversing", "near_intervention", "clipped"):
        assert bool(sample[flag]) == row[flag]
    assert (int(sample["dataset_id"]), int(sample["embodiment_id"])) == (row["dataset_id"], row["embodiment_id"])
    assert (int(sample["context_stride"]), int(sample["context_distinct_frames"])) == (
        row["context_stride"],
        row["context_distinct_frames"],
    )
    obs = np.stack(
        [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR_RGB).transpose(2, 0, 1) for j in row["jpegs"]]
    )
    assert sample["obs"].dtype == torch.uint8 and np.array_equal(sample["obs"].cpu().numpy(), obs)
    assert sample["obs_mask"].all() and sample["traj_mask"].all()


@pytest.mark.parametrize("fmt", FORMATS)
def test_tensors_match_the_source_bit_for_bit(build, truth, fmt):
    stream = ShardStream(str(build), fmt=fmt)
    samples = list(stream)
    assert len(samples) == len(truth)
    for s in samples:
        assert s["obs"].shape == (11, 3, 128, 352) and s["traj"].shape == (20, 3) and s["vo"].shape == (10, 3)
        _check_sample(s, truth)


@pytest.mark.parametrize("transport", ["chunks", "batches"])
def test_every_transport_gives_the_collated_batches(build, truth, transport):
    def loader(transport):
        return ResumableLoader(
            ShardStream(str(build), config=StreamConfig(seed=1)), batch_size=5, num_workers=2, transport=transport
        )

    # The loop holds every batch: recycled buffers must never be written while a batch uses them.
    ours, collated = list(loader(transport)), list(loader("samples"))
    _assert_same_batches(ours, collated)
    for i in range(len(ours[0]["tick"])):
        _check_sample({k: v[i] for k, v in ours[0].items()}, truth)
    # A loop that drops each batch before the next: buffers are recycled, the pixels stay right.
    sums = [b["obs"].sum(dim=(1, 2, 3, 4)) for b in loader(transport)]
    assert all(torch.equal(s, c["obs"].sum(dim=(1, 2, 3, 4))) for s, c in zip(sums, collated))


def _assert_same_batches(ours: list[dict], reference: list[dict]) -> None:
    assert len(ours) == len(reference)
    for p, c in zip(ours, reference):
        assert set(p) == set(c)
        for k in p:
            if isinstance(p[k], torch.Tensor):
                assert p[k].dtype == c[k].dtype and torch.equal(p[k], c[k]), k
            else:
                assert list(p[k]) == list(c[k]), k


def test_strided_windows_are_the_strided_frames_in_every_transport_and_format(strided_build):
    truth = _truth_of(strided_build)
    assert {row["context_stride"] for row in truth.values()} == {1, 2, 3}
    for fmt in FORMATS:
        samples = list(ShardStream(str(strided_build), fmt=fmt))
        assert sorted((s["episode_id"], int(s["tick"])) for s in samples) == sorted(truth)
        for s in samples:
            assert s["obs"].shape == (11, 3, 128, 352)
            _check_sample(s, truth)

    def loader(transport):
        return ResumableLoader(
            ShardStream(str(strided_build), config=StreamConfig(seed=2)),
            batch_size=5,
            num_workers=2,
            transport=transport,
        )

    reference = list(loader("samples"))
    for transport in ("chunks", "batches"):
        _assert_same_batches(list(loader(transport)), reference)
    ds = ChunkSamples(str(strided_build), "train")
    assert len(ds) == len(truth)
    for i in (0, len(ds) // 3, len(ds) - 1):
        _check_sample(ds[i], truth)


def test_map_style_dataset_over_parquet(build, truth):
    ds = ChunkSamples(str(build), "train")
    assert len(ds) == len(truth)
    picks = [0, 1, len(ds) // 2, len(ds) - 1]
    for i in picks:
        _check_sample(ds[i], truth)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=16, shuffle=True, num_workers=2, generator=torch.Generator().manual_seed(0)
    )
    assert sorted(_keys(loader)) == sorted(truth)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_fsspec_urls(build, truth):
    stream = ShardStream(f"file://{build}/wds/train", config=StreamConfig(seed=1))
    assert sorted((s["episode_id"], int(s["tick"])) for s in stream) == sorted(truth)


def _broken_copy(build: Path, dst: Path, fmt: str, how: str) -> Path:
    shutil.copytree(build / fmt, dst / fmt)
    shutil.copytree(build / "shards" / fmt, dst / "shards" / fmt)  # the shard folders' indexes
    shard = sorted((dst / fmt / "train").glob("*.tar" if fmt == "wds" else "*.parquet"))[1]
    data = bytearray(shard.read_bytes())
    if how == "truncate":
        data = data[: len(data) // 2]
    else:  # flip bytes inside the first chunk's frames
        for k in range(len(data) // 3, len(data) // 3 + 8):
            data[k] ^= 0x5A
    shard.write_bytes(bytes(data))
    return shard


@pytest.mark.timeout(120)
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("how", ["corrupt", "truncate"])
def test_a_broken_shard_raises_an_error_naming_it(build, tmp_path, fmt, how):
    shard = _broken_copy(build, tmp_path, fmt, how)
    loader = ResumableLoader(ShardStream(str(tmp_path), fmt=fmt), batch_size=8, num_workers=2)
    with pytest.raises(ShardReadError, match=shard.name):
        list(loader)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("fmt", FORMATS)
def test_a_broken_shard_can_be_skipped_and_counted(build, tmp_path, truth, fmt):
    shard = _broken_copy(build, tmp_path, fmt, "truncate")
    stream = ShardStream(str(tmp_path), fmt=fmt, config=StreamConfig(on_error="skip"))
    loader = ResumableLoader(stream, batch_size=8, num_workers=2)
    keys = _keys(loader)
    broken = next(i for i, s in enumerate(stream.index.shards) if s.url.endswith(shard.name))
    lost = int(stream.index.n_targets[stream.index.shard == broken].sum())
    assert lost > 0 and loader.skipped == lost
    assert len(keys) == len(set(keys)) == len(truth) - lost and set(keys) <= set(truth)


def test_train_tiny_reports_the_data_wait_share(build, capsys):
    main = runpy.run_path(str(REPO / "examples/train_tiny.py"), run_name="train_tiny")["main"]
    assert main(["--build", str(build), "--steps", "3", "--batch-size", "2", "--workers", "0", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["steps"] == 3 and 0.0 <= report["data_wait_share"] <= 1.0 and np.isfinite(report["final_loss"])


def test_loader_bench_reports_every_ratio(build):
    from fleetdata.bench.loader import BenchConfig, run_bench

    cfg = BenchConfig(workers=0, rounds=2, baseline_samples=16, batch_size=8)
    result = run_bench(build_dir=build, cfg=cfg)
    for key in (
        "ours_sps",
        "gnm_sps",
        "lerobot_sps",
        "ceiling_sps",
        "ours_vs_gnm",
        "ours_vs_lerobot",
        "ours_vs_ceiling",
        "ours_vs_ceiling_per_cpu_s",
    ):
        assert result[key] > 0, key
    rounds = result["rounds_sps"]
    for other in ("gnm", "lerobot", "ceiling"):  # each ratio pairs the two loaders' runs of one round
        paired = np.median([a / b for a, b in zip(rounds["ours"], rounds[other])])
        assert result[f"ours_vs_{other}"] == pytest.approx(paired, rel=0.01, abs=0.006), other
    assert (
        result["data"]["samples"]
        == pa.concat_tables(pq.read_table(p) for p in (build / "samples").glob("*.parquet")).num_rows - 11
    )


def test_the_loader_bench_ceiling_cuts_the_loaders_windows_in_its_order(build):
    """The ceiling does ours's work: per worker slot, the same obs, batch for batch."""
    from fleetdata.bench.loader import ceiling_batches, ceiling_shares

    stream = ShardStream(str(build), "train", fmt="wds")
    shares = ceiling_shares(stream, 2, 8)
    assert sum(s.samples for s in shares) == stream.rank_samples(2)
    ours: dict[int, list[np.ndarray]] = {0: [], 1: []}
    for batch in ResumableLoader(stream, 8, num_workers=2):
        ours[int(batch["worker"][0])].append(batch["obs"].movedim(-3, -1).numpy().copy())
    for slot, share in enumerate(shares):
        ceiling = [obs.copy() for obs in ceiling_batches(share, 8)]
        assert len(ceiling) == len(ours[slot])
        for a, b in zip(ceiling, ours[slot]):
            np.testing.assert_array_equal(a, b)


def test_host_buffers_are_reused_only_when_no_tensor_uses_them():
    from fleetdata.loaders.packed import HostBuffers

    pool = HostBuffers(max_buffers=2)
    a = pool.empty((4, 8))
    part = a[1:]  # a view keeps the buffer in use after `a` is gone
    address = part.data_ptr() - part.storage_offset()
    del a
    b = pool.empty((4, 8))
    assert b.untyped_storage().data_ptr() != address
    del part
    c = pool.empty((3, 8))
    assert c.untyped_storage().data_ptr() == address and c.shape == (3, 8)
    d = pool.empty((4, 8))  # pool full, both in use: fresh memory
    assert d.untyped_storage().data_ptr() not in (address, b.untyped_storage().data_ptr())


def test_a_batch_buffer_returns_to_its_worker_only_once_the_loop_holds_none_of_it():
    from fleetdata.loaders.batches import BatchBuffers, BatchReceiver

    free = torch.zeros((1, 2), dtype=torch.int8)
    buffers, receiver = BatchBuffers(free, 0, shared=False), BatchReceiver("cpu", free)
    int64 = np.dtype(np.int64).str
    sent = {
        "worker": 0,
        "layout": (
            ("context_stride", int64, (), 0),
            ("pos", int64, (), 1),
            ("visit", int64, (), 2),
            ("rel", int64, (), 3),
        ),
        "fields": {int64: np.ones((3, 4), np.int64)},
        "episode_id": ["e"] * 3,
        "loader_worker": 0,
    }
    k, obs = buffers.take(3)
    obs[:] = 7
    batch = receiver({**sent, "obs": obs, "buffer": k})
    view = batch.pop("obs")[1:, 2]  # a view of the buffer, kept by the loop
    del batch
    receiver._reclaim()
    assert free[0, k] == 0 and buffers.take(3)[0] != k  # in use: the worker makes another
    del view
    receiver._reclaim()
    assert free[0, k] == 1
    again, reused = buffers.take(2)
    assert again == k and free[0, k] == 0 and bool((reused == 7).all())  # the same memory, handed out again
