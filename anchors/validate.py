"""Input checks shared by the anchor functions; each failure is a ValueError that says what."""

from __future__ import annotations

import numpy as np

from .blocks import check_finite

FINITE_CHECK_ROWS = 262_144  # rows per NaN check, so the check never copies the whole input


def check_features(X: np.ndarray) -> np.ndarray:
    """X as a float64 (N, F) array with N, F >= 1 and only finite values."""
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[0] < 1 or X.shape[1] < 1:
        raise ValueError(f"expected a non-empty (N, F) array, got shape {X.shape}")
    if not np.issubdtype(X.dtype, np.number):
        raise ValueError(f"expected a numeric array, got dtype {X.dtype}")
    X = X.astype(np.float64, copy=False)
    for start in range(0, X.shape[0], FINITE_CHECK_ROWS):
        check_finite(X[start : start + FINITE_CHECK_ROWS], start)
    return X


def check_trajectory_shape(shape: tuple) -> None:
    """Trajectories are (N, T, 3): T waypoints of normalised (dx, dy, dθ)."""
    if len(shape) != 3 or shape[2] != 3 or shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"expected trajectories of shape (N, T, 3), got {tuple(shape)}")


def resolve_sizes(n: int, k: int, size_min: int, size_max: int | None) -> tuple[int, int]:
    """(lo, hi) cluster size bounds for n points in k clusters; hi = n when size_max is None."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if k > n:
        raise ValueError(f"k={k} clusters is more than the {n} samples")
    if int(size_min) != size_min or size_min < 0:
        raise ValueError(f"size_min must be a non-negative integer, got {size_min}")
    lo = int(size_min)
    hi = n if size_max is None else size_max
    if int(hi) != hi or hi < 1:
        raise ValueError(f"size_max must be a positive integer, got {size_max}")
    hi = min(int(hi), n)
    if lo * k > n:
        raise ValueError(f"size_min={lo} x k={k} = {lo * k} exceeds the {n} samples")
    if hi * k < n:
        raise ValueError(f"size_max={hi} x k={k} = {hi * k} is less than the {n} samples")
    if hi < lo:
        raise ValueError(f"size_max={hi} is below size_min={lo}")
    return lo, hi
