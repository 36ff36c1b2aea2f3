"""Anchors at scale (issue #18): the streaming sample reader, float32 storage that leaves every
result bitwise unchanged, and the single-size benchmark's JSON."""

import hashlib
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.anchors import stage
from fleetdata.anchors.io import trajectory_hash, write_anchors
from fleetdata.anchors.kmeans import fit_constrained_kmeans
from fleetdata.anchors.metrics import evaluate_anchors
from fleetdata.bench import anchors as bench
from fleetdata.pipeline.sample_data.synthetic_trajectories import synthetic_trajectories
from fleetdata.schemas import layout
from fleetdata.storage.atomic import write_parquet_atomic
from tests.anchor_samples import REGISTRY, samples_table

EPISODES = {"ep_a": (420, 1, 6.0), "ep_b": (95, 2, 2.5), "ep_c": (0, 1, 6.0), "ep_d": (700, 3, 6.0)}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A build root whose samples/ holds the EPISODES, several row groups per file."""
    out = tmp_path_factory.mktemp("build")
    for ep, (n, seed, scale) in EPISODES.items():
        path = out / layout.SAMPLES.format(episode_id=ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(samples_table(ep, n, seed, scale), path, row_group_size=128)
    return out


def _files(root):
    return [root / layout.SAMPLES.format(episode_id=ep) for ep in EPISODES]


def _concat(files):
    """The reader before issue #18: one concatenated table, traj as float64."""
    cols = ["episode_id", "tick", "dataset_id", "split", "traj_norm", "scale_m"]
    return pa.concat_tables([pq.read_table(f, columns=cols) for f in files])


def test_streaming_reader_equals_the_concat_path(root, monkeypatch):
    monkeypatch.setattr(stage, "READ_BATCH_ROWS", 100)  # several batches per row group and file
    files = _files(root)
    got = stage.read_samples(files)
    table = _concat(files)
    traj = table.column("traj_norm").combine_chunks().flatten().to_numpy().reshape(-1, 20, 3)
    assert stage.count_rows(files) == [n for n, _, _ in EPISODES.values()]
    assert got.traj.dtype == np.float32 and got.traj.shape == traj.shape
    assert np.array_equal(got.traj, traj)
    assert np.array_equal(got.traj.astype(np.float64), traj.astype(np.float64))
    assert np.array_equal(got.scale_m, table.column("scale_m").to_numpy())
    assert np.array_equal(got.dataset_id, table.column("dataset_id").to_numpy())
    assert got.episode_id.equals(table.column("episode_id")) and got.tick.equals(table.column("tick"))


def test_no_files_reads_no_rows():
    got = stage.read_samples([])
    assert got.traj.shape == (0, 20, 3) and len(got.episode_id) == 0


def _old_run_anchors(root, out, k):
    """run_anchors before issue #18 (float64 concat path), writing under out."""
    table = _concat(_files(root))
    traj = table.column("traj_norm").combine_chunks().flatten().to_numpy().reshape(-1, 20, 3).astype(np.float64)
    scale = table.column("scale_m").to_numpy().astype(np.float64)
    fit = fit_constrained_kmeans(traj, k=k, seed=0)
    evaluation = evaluate_anchors(traj, fit.anchors, fit.labels, scale)
    names = {d.id: d.name for d in REGISTRY.datasets.values()}
    ids = table.column("dataset_id").to_numpy()
    scales_m = {names[int(i)]: float(scale[ids == i][0]) for i in np.unique(ids)}
    write_anchors(
        out / layout.ANCHORS_DIR,
        fit,
        scales_m,
        evaluation,
        data_hash=trajectory_hash(traj),
        metrics_by_split={"train": evaluation.metrics},
        fitted_on={"splits": ["train"], "episodes": len(EPISODES), "samples": len(traj)},
    )
    assignment = pa.table(
        {
            "episode_id": table.column("episode_id"),
            "tick": table.column("tick"),
            "anchor_id": pa.array(evaluation.nearest.astype(np.int16)),
        }
    )
    write_parquet_atomic(assignment, out / layout.ANCHOR_ASSIGNMENT)


def _digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_run_anchors_writes_the_same_bytes_as_before(root, tmp_path):
    result = stage.run_anchors(root, {"train": list(EPISODES)}, REGISTRY, k=8)
    _old_run_anchors(root, tmp_path, k=8)
    new, old = _digests(root / layout.ANCHORS_DIR), _digests(tmp_path / layout.ANCHORS_DIR)
    assert set(new) == {
        "anchors.json",
        "anchors.npy",
        "anchors_m.npz",
        "assignment.npz",
        "assignment.parquet",
        "usage.parquet",
    }
    assert {n: d for n, d in new.items() if n != "usage.parquet"} == old
    assert result.k == 8 and result.anchors_sha256 == new["anchors.npy"]
    assert result.scales_m == {"scand_jackal": 6.0, "sacson": 2.5}


def test_usage_counts_every_sample_by_dataset_split_and_nearest_anchor(root):
    stage.run_anchors(root, {"train": ["ep_a", "ep_c"], "eval": ["ep_b"], "test": ["ep_d"]}, REGISTRY, k=8)
    assignment = pq.read_table(root / layout.ANCHOR_ASSIGNMENT).to_pylist()
    expected: dict = {}
    for row in assignment:
        ep = row["episode_id"]
        split = "train" if ep in ("ep_a", "ep_c") else "eval" if ep == "ep_b" else "test"
        dataset = pq.read_table(root / layout.SAMPLES.format(episode_id=ep), columns=["dataset_id"])[0][0].as_py()
        key = (dataset, split, row["anchor_id"])
        expected[key] = expected.get(key, 0) + 1
    usage = pq.read_table(root / layout.ANCHOR_USAGE).to_pylist()
    assert {(u["dataset_id"], u["split"], u["anchor_id"]): u["count"] for u in usage} == expected
    assert all(u["count"] > 0 for u in usage)


def test_run_anchors_without_samples_writes_nothing(root, tmp_path):
    assert stage.run_anchors(tmp_path, {}, REGISTRY) is None
    assert not (tmp_path / layout.ANCHORS_DIR).exists()


def test_held_out_samples_shape_no_anchor_but_get_their_nearest(root, tmp_path):
    """Anchors fitted on train only: adding eval and test episodes changes no anchor byte; every
    sample is assigned, and the held-out splits get their own (out-of-sample) metrics."""
    train, held = ["ep_a", "ep_c"], ["ep_b", "ep_d"]  # ep_c has no samples
    alone = tmp_path / "alone"
    shutil.copytree(root / "samples", alone / "samples")
    stage.run_anchors(alone, {"train": train}, REGISTRY, k=8)
    result = stage.run_anchors(root, {"train": train, "eval": held[:1], "test": held[1:]}, REGISTRY, k=8)
    npy = layout.ANCHORS
    assert (root / npy).read_bytes() == (alone / npy).read_bytes()
    meta = json.loads((root / layout.ANCHORS_META).read_text())
    n = {ep: pq.read_metadata(root / layout.SAMPLES.format(episode_id=ep)).num_rows for ep in EPISODES}
    assert meta["fitted_on"] == {"splits": ["train"], "episodes": 2, "samples": n[train[0]] + n[train[1]]}
    assert result.fitted_on == meta["fitted_on"]
    assert sorted(meta["metrics_by_split"]) == ["eval", "test", "train"]
    assert meta["metrics_by_split"]["train"] == meta["metrics"]
    assert meta["metrics_by_split"]["eval"]["n_samples"] == n[held[0]]
    assert meta["metrics_by_split"]["eval"]["cluster_size_min"] is None
    assignment = pq.read_table(root / layout.ANCHOR_ASSIGNMENT)
    assert assignment.num_rows == sum(n.values())
    with pytest.raises(ValueError, match="unknown splits"):
        stage.run_anchors(root, {"holdout": train}, REGISTRY, k=8)


@pytest.mark.parametrize("use_yaw", [False, True])
def test_float32_input_fits_bitwise_like_its_float64_copy(use_yaw):
    traj = synthetic_trajectories(3000, seed=4, dtype=np.float32)
    kw = dict(seed=1, max_iter=8, chunk_size=700, init_size=1000, use_yaw=use_yaw)
    a = fit_constrained_kmeans(traj, 12, **kw)
    b = fit_constrained_kmeans(traj.astype(np.float64), 12, **kw)
    for name in ("centers", "anchors", "labels", "prices", "sizes"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.cost == b.cost and a.iterations == b.iterations


def test_hash_as_float64_equals_the_float64_copys_hash():
    traj = synthetic_trajectories(1000, seed=2, dtype=np.float32)
    assert trajectory_hash(traj, dtype=np.float64) == trajectory_hash(traj.astype(np.float64))
    assert trajectory_hash(traj) != trajectory_hash(traj.astype(np.float64))


def test_chunked_float32_generation_equals_rounding_the_float64_array(monkeypatch):
    monkeypatch.setattr("fleetdata.pipeline.sample_data.synthetic_trajectories.GEN_ROWS", 333)
    chunked = synthetic_trajectories(1000, seed=8, dtype=np.float32)
    monkeypatch.setattr("fleetdata.pipeline.sample_data.synthetic_trajectories.GEN_ROWS", 10**6)
    whole = synthetic_trajectories(1000, seed=8)
    assert whole.dtype == np.float64 and np.array_equal(chunked, whole.astype(np.float32))


def test_single_size_bench_reports_the_ratio_memory_and_size_min():
    out = bench.run_bench(sizes=(3000,), kmc=False)
    n = "3000"
    for key in ("ours_s", "sklearn_s", "ours_cpu_s", "sklearn_cpu_s", "ours_vs_sklearn", "ours_vs_sklearn_cpu"):
        assert set(out[key]) == {n} and out[key][n] > 0, key
    assert np.isclose(out["ours_vs_sklearn"][n], out["ours_s"][n] / out["sklearn_s"][n])
    for method in ("ours", "sklearn"):
        assert out["peak_rss_gib"][method][n] >= out["start_rss_gib"][method][n] > 0
        assert out["cost"][method][n] > 0
    assert out["max_rss_gib"] >= max(out["peak_rss_gib"]["ours"][n], out["peak_rss_gib"]["sklearn"][n]) * 0.99
    assert out["size_min"][n] == 3000 // (4 * bench.K)
    assert out["min_cluster"]["ours"][n] >= out["size_min"][n] and out["min_cluster_ok"] is True
    assert out["kmc_s"] == {} and "disabled" in out["kmc_skipped"]
    assert out["ours_no_init_refine_s"] is None
    assert out["settings"]["threads"] >= 1


def test_kmc_is_skipped_above_its_size_limit():
    assert "hours" in bench.kmc_skip_reason([2 * 10**7], kmc=True)
    assert bench.kmc_skip_reason([bench.KMC_MAX_N], kmc=True) is None
    assert bench.kmc_skip_reason([700, 10**7], kmc=True) is None
