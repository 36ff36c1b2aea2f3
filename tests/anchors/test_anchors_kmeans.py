"""Constrained K-means fits: bounds honoured, exact final assignment, determinism, dask parity."""

import dask
import dask.array as da
import numpy as np
import pytest

from fleetdata.anchors.assign import constrained_assign
from fleetdata.anchors.kmeans import feature_columns, fit_constrained_kmeans, fit_constrained_kmeans_dask
from fleetdata.pipeline.sample_data.synthetic_trajectories import synthetic_trajectories

K = 16


@pytest.fixture(scope="module")
def traj():
    return synthetic_trajectories(4000, seed=5)


@pytest.fixture(scope="module")
def fit(traj):
    return fit_constrained_kmeans(traj, K, seed=7, chunk_size=1000, max_iter=40)


def features(traj, use_yaw=False):
    cols = feature_columns(traj.shape[1], use_yaw)
    flat = traj.reshape(len(traj), -1)
    return flat if cols is None else flat[:, cols]


def test_default_size_min_is_honoured(traj, fit):
    assert fit.size_min == len(traj) // (4 * K)
    assert fit.sizes.min() >= fit.size_min
    assert fit.sizes.sum() == len(traj) and fit.labels.shape == (len(traj),)


def test_binding_bounds_have_prices(traj):
    f = fit_constrained_kmeans(traj, K, size_min=200, size_max=320, seed=7, max_iter=12)
    assert f.sizes.min() >= 200 and f.sizes.max() <= 320
    # Complementary slackness: a bonus only at size_min, a penalty only at size_max.
    assert (f.prices > 0).any() and (f.prices < 0).any()
    assert (f.sizes[f.prices > 0] == 200).all() and (f.sizes[f.prices < 0] == 320).all()


def test_final_labels_are_the_exact_constrained_assignment(traj, fit):
    X = features(traj)
    labels, _ = constrained_assign(X, fit.centers, fit.size_min)
    d = ((X[:, None] - fit.centers[None]) ** 2).sum(-1)
    ours = d[np.arange(len(X)), fit.labels].sum()
    assert np.isclose(ours, d[np.arange(len(X)), labels].sum(), rtol=1e-12)
    assert np.isclose(fit.cost, ours, rtol=1e-9)


def test_anchors_layout(traj, fit):
    assert fit.anchors.shape == (K, 20, 3) and fit.centers.shape == (K, 40)
    assert np.array_equal(fit.anchors[:, :, :2].reshape(K, -1), fit.centers)
    theta = np.stack([traj[fit.labels == j, :, 2].mean(0) for j in range(K)])
    assert np.allclose(fit.anchors[:, :, 2], theta, atol=1e-12)


def test_same_seed_same_anchors_bitwise(traj, fit):
    again = fit_constrained_kmeans(traj, K, seed=7, chunk_size=1000, max_iter=40)
    for name in ("centers", "anchors", "labels", "prices", "sizes"):
        assert np.array_equal(getattr(fit, name), getattr(again, name)), name
    other = fit_constrained_kmeans(traj, K, seed=8, chunk_size=1000, max_iter=40)
    assert not np.array_equal(fit.centers, other.centers)


def test_dask_matches_numpy_bitwise(traj, fit):
    darr = da.from_array(traj, chunks=(1000, 20, 3))
    with dask.config.set(scheduler="threads"):
        dfit = fit_constrained_kmeans_dask(darr, K, seed=7, chunk_size=1000, max_iter=40)
    for name in ("centers", "anchors", "labels", "prices", "sizes"):
        assert np.array_equal(getattr(fit, name), getattr(dfit, name)), name
    assert fit.cost == dfit.cost and fit.iterations == dfit.iterations


def test_sampled_fit_assigns_every_row_within_bounds(traj):
    f = fit_constrained_kmeans(traj, K, seed=1, sample_size=1500, chunk_size=700, size_max=400)
    assert f.n_fit == 1500 and f.labels.shape == (len(traj),)
    assert f.sizes.min() >= f.size_min and f.sizes.max() <= 400
    darr = da.from_array(traj, chunks=(700, 20, 3))
    d = fit_constrained_kmeans_dask(darr, K, seed=1, sample_size=1500, chunk_size=700, size_max=400, scheduler="sync")
    assert np.array_equal(f.labels, d.labels) and np.array_equal(f.centers, d.centers)


def test_theta_features(traj):
    f = fit_constrained_kmeans(traj, 8, seed=2, use_yaw=True, max_iter=20)
    assert f.centers.shape == (8, 60)
    assert np.array_equal(f.anchors.reshape(8, -1), f.centers)
    assert f.sizes.min() >= f.size_min


@pytest.mark.parametrize(
    "kwargs,msg",
    [
        ({"k": 11}, "more than"),
        ({"k": 2, "size_min": 6}, "size_min"),
        ({"k": 2, "size_max": 4}, "size_max"),
        ({"k": 2, "sample_size": 1}, "sample_size"),
        ({"k": 2, "max_iter": -1}, "max_iter"),
    ],
)
def test_bad_parameters_raise(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        fit_constrained_kmeans(synthetic_trajectories(10, 0), **kwargs)


def test_bad_input_raises():
    t = synthetic_trajectories(50, 0)
    t[17, 3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_constrained_kmeans(t, 4)
    with pytest.raises(ValueError, match="NaN"):
        fit_constrained_kmeans_dask(da.from_array(t, chunks=(10, 20, 3)), 4, scheduler="sync")
    with pytest.raises(ValueError, match="shape"):
        fit_constrained_kmeans(np.zeros((50, 20, 2)), 4)
