"""Anchor artefacts (atomic writes, metres, metadata), input hashing and quality metrics."""

import json
import os

import dask.array as da
import numpy as np
import pytest

from fleetdata.anchors.io import trajectory_hash, write_anchors
from fleetdata.anchors.kmeans import fit_constrained_kmeans
from fleetdata.anchors.metrics import evaluate_anchors
from fleetdata.pipeline.sample_data.synthetic_trajectories import synthetic_trajectories
from fleetdata.schemas.trajectory import nearest_anchor
from fleetdata.schemas.trajectory import traj_in_metres as anchors_in_metres
from fleetdata.storage import atomic


@pytest.fixture(scope="module")
def traj():
    return synthetic_trajectories(1200, seed=3)


@pytest.fixture(scope="module")
def fit(traj):
    return fit_constrained_kmeans(traj, 8, seed=0, max_iter=15)


@pytest.fixture(scope="module")
def scale(traj):
    return np.where(np.arange(len(traj)) % 2 == 0, 6.0, 2.5)  # two datasets' s_d


def brute_metrics(traj, anchors, scale):
    d = np.linalg.norm(traj[:, None, :, :2] - anchors[None, :, :, :2], axis=-1)
    ade = d.mean(axis=2).min(axis=1) * scale
    fde = d[:, :, -1].min(axis=1) * scale

    def feat(t):
        return t[..., :2].reshape(len(t), -1)

    nearest = ((feat(traj)[:, None] - feat(anchors)[None]) ** 2).sum(-1).argmin(1)
    return ade, fde, nearest


def test_metrics_match_brute_force(traj, fit, scale):
    ev = evaluate_anchors(traj, fit.anchors, fit.labels, scale, chunk_size=500)
    ade, fde, nearest = brute_metrics(traj, fit.anchors, scale)
    m = ev.metrics
    assert np.isclose(m.min_ade_m, ade.mean(), rtol=1e-5)
    assert np.isclose(m.min_fde_m, fde.mean(), rtol=1e-5)
    assert abs(m.share_min_ade_le_0_5m - (ade <= 0.5).mean()) <= 2 / len(traj)
    assert abs(m.share_min_ade_le_1_0m - (ade <= 1.0).mean()) <= 2 / len(traj)
    assert np.array_equal(ev.nearest, nearest)
    assert m.nearest_count_min == np.bincount(nearest, minlength=8).min()
    assert m.cluster_size_min == fit.sizes.min() and m.cluster_size_max == fit.sizes.max()
    assert np.array_equal(nearest_anchor(traj, fit.anchors), nearest)


def test_metrics_on_dask_match_numpy(traj, fit, scale):
    a = evaluate_anchors(traj, fit.anchors, fit.labels, scale)
    b = evaluate_anchors(
        da.from_array(traj, chunks=(300, 20, 3)),
        fit.anchors,
        fit.labels,
        da.from_array(scale, chunks=250),
        scheduler="sync",
    )
    assert np.array_equal(a.nearest, b.nearest)
    assert np.isclose(a.metrics.min_ade_m, b.metrics.min_ade_m, rtol=1e-12)


def test_hash_is_chunking_independent_and_value_sensitive(traj):
    h = trajectory_hash(traj)
    assert h == trajectory_hash(da.from_array(traj, chunks=(77, 20, 3)))
    other = traj.copy()
    other[5, 5, 0] += 1e-12
    assert trajectory_hash(other) != h
    assert trajectory_hash(traj.astype(np.float32)) != h


def test_write_anchors(tmp_path, traj, fit, scale):
    ev = evaluate_anchors(traj, fit.anchors, fit.labels, scale)
    paths = write_anchors(
        tmp_path / "anchors", fit, {"sidewalks300": 6.0, "scand": 2.5}, ev, data_hash=trajectory_hash(traj)
    )
    out = tmp_path / "anchors"
    assert sorted(os.listdir(out)) == ["anchors.json", "anchors.npy", "anchors_m.npz", "assignment.npz"]
    assert np.array_equal(np.load(paths["anchors.npy"]), fit.anchors)
    metres = np.load(paths["anchors_m.npz"])
    assert np.allclose(metres["scand"][..., :2], fit.anchors[..., :2] * 2.5)
    assert np.allclose(metres["sidewalks300"][..., 2], fit.anchors[..., 2] * np.pi)
    ids = np.load(paths["assignment.npz"])
    assert np.array_equal(ids["constrained"], fit.labels)
    assert np.array_equal(ids["nearest"], ev.nearest)
    meta = json.loads(paths["anchors.json"].read_text())
    assert meta["k"] == 8 and meta["dims"] == "xy" and meta["seed"] == 0
    assert meta["size_min"] == fit.size_min and meta["data_hash"] == trajectory_hash(traj)
    assert meta["metrics"]["min_ade_m"] == ev.metrics.min_ade_m
    assert set(meta["files"]) == {"anchors.npy", "anchors_m.npz", "assignment.npz"}


def test_failed_write_keeps_old_file(tmp_path, fit, monkeypatch):
    write_anchors(tmp_path, fit, {"d": 1.0})
    before = (tmp_path / "anchors.npy").read_bytes()

    def boom(*args):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", boom)
    changed = fit_constrained_kmeans(synthetic_trajectories(400, 9), 8, seed=1, max_iter=3)
    with pytest.raises(OSError):
        write_anchors(tmp_path, changed, {"d": 1.0})
    assert (tmp_path / "anchors.npy").read_bytes() == before
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_bad_scales_raise(traj, fit):
    with pytest.raises(ValueError, match="scale"):
        anchors_in_metres(fit.anchors, 0.0)
    with pytest.raises(ValueError, match="scale"):
        evaluate_anchors(traj, fit.anchors, fit.labels, -np.ones(len(traj)))
