"""Anchors on a dask.distributed cluster: the block passes run as tasks on worker processes and
the fit, the evaluation and the stage's files equal the in-process ones bitwise."""

import hashlib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from distributed import Client, LocalCluster

from fleetdata.anchors import stage
from fleetdata.anchors.kmeans import fit_constrained_kmeans, fit_constrained_kmeans_cluster, scatter_blocks
from fleetdata.bench import anchors as bench
from fleetdata.pipeline.sample_data.synthetic_trajectories import synthetic_trajectories
from fleetdata.schemas import layout
from tests.anchor_samples import REGISTRY, samples_table

K = 12
CHUNK = 700  # several blocks per worker at a small N


@pytest.fixture(scope="module")
def client():
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        with Client(cluster) as c:
            yield c


@pytest.fixture(scope="module")
def traj():
    return synthetic_trajectories(5000, seed=11, dtype=np.float32)


def _executed(dask_worker):
    return dask_worker.state.executed_count


def _same_fit(a, b):
    for name in ("centers", "anchors", "labels", "prices", "sizes"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert (a.cost, a.iterations, a.converged, a.size_min) == (b.cost, b.iterations, b.converged, b.size_min)


@pytest.mark.parametrize(
    "kw",
    [
        dict(max_iter=15, init_size=1500),  # init refinement on a subset, then all rows
        dict(max_iter=6, sample_size=2500, size_max=700),  # a sample, then the full-data pass
        dict(max_iter=6, use_yaw=True, init_size=1500),
    ],
)
def test_cluster_fit_equals_in_process_fit_bitwise(client, traj, kw):
    local = fit_constrained_kmeans(traj, K, seed=3, chunk_size=CHUNK, **kw)
    futures, rows = scatter_blocks(client, traj, CHUNK)
    assert len({w for ws in client.who_has(futures).values() for w in ws}) == 2  # both workers hold blocks
    remote = fit_constrained_kmeans_cluster(client, futures, rows, traj.shape[1], K, seed=3, chunk_size=CHUNK, **kw)
    _same_fit(local, remote)
    assert remote.sizes.min() >= local.size_min


def test_cluster_passes_run_on_the_workers(client, traj):
    futures, rows = scatter_blocks(client, traj, CHUNK)
    before = client.run(_executed)
    fit_constrained_kmeans_cluster(client, futures, rows, traj.shape[1], K, seed=3, chunk_size=CHUNK, max_iter=3)
    after = client.run(_executed)
    assert len(after) == 2 and all(after[w] > before.get(w, 0) for w in after)


def test_cluster_fit_rejects_blocks_unlike_numpy_blocks(client, traj):
    futures, rows = scatter_blocks(client, traj, CHUNK)
    with pytest.raises(ValueError, match="blocks must hold"):
        fit_constrained_kmeans_cluster(client, futures, rows, traj.shape[1], K, chunk_size=CHUNK + 1)


def _in_a_cluster() -> bool:
    with stage.cluster_client() as c:
        return c is not None


def test_cluster_client_only_inside_a_worker_of_a_multi_worker_cluster(client):
    assert not _in_a_cluster()
    assert client.submit(_in_a_cluster, pure=False).result()


def test_block_pieces_split_files_at_block_bounds():
    # files of 3, 0, 5 and 4 rows; rows [2, 12) in blocks of 4
    assert stage.block_pieces([3, 0, 5, 4], 2, 12, 4) == [
        [(0, 2, 3), (2, 0, 3)],
        [(2, 3, 5), (3, 0, 2)],
        [(3, 2, 4)],
    ]


def _digests(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_stage_on_the_cluster_writes_the_in_process_bytes(client, tmp_path):
    """run_anchors as a task on a 2-worker cluster (block reads and passes on the workers) and
    in this process give the same files; 70,000 train rows make two blocks, the first ending
    inside a file."""
    episodes = {"ep_x": (40_000, 1, 6.0), "ep_y": (30_000, 2, 2.5), "ep_z": (700, 3, 6.0)}
    for where in ("here", "cluster"):
        for ep, (n, seed, scale) in episodes.items():
            path = tmp_path / where / layout.SAMPLES.format(episode_id=ep)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(samples_table(ep, n, seed, scale), path, row_group_size=8192)
    splits = {"train": ["ep_x", "ep_y"], "test": ["ep_z"]}
    kw = dict(k=8, seed=2, sample_size=6000)
    here = stage.run_anchors(tmp_path / "here", splits, REGISTRY, **kw)
    there = client.submit(stage.run_anchors, tmp_path / "cluster", splits, REGISTRY, **kw, pure=False).result()
    a, b = _digests(tmp_path / "here" / layout.ANCHORS_DIR), _digests(tmp_path / "cluster" / layout.ANCHORS_DIR)
    assert a == b and len(a) == 6
    assert here == there


def test_bench_cluster_run_reports_same_bytes():
    out = bench.cluster_run(synthetic_trajectories(3000, seed=2, dtype=np.float32), seed=0)
    assert out["same_bytes"] is True and out["workers"] == 2
    assert out["cluster_vs_in_process"] == out["cluster_s"] / out["in_process_s"]
