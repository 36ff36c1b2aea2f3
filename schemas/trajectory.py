"""Trajectory maths shared by labels, normalize, anchors, preferences, the report and the loaders.

Frames follow REP-103 (x forward, y left, θ counter-clockwise). A trajectory is (..., T, 3) of
(dx, dy, dθ) in the robot frame at its start: metres, metres, radians (``traj_m``), or
*normalised* (``traj_norm``): dx, dy divided by the dataset's scale ``scale_m`` (metres per
normalised unit, > 0) and clipped to [-1, 1]; dθ divided by π, not clipped.

- :func:`in_robot_frame` / :func:`relative_poses`: odom-frame points / poses in the robot frame
  at a pose;
- :func:`normalize_traj` / :func:`exceeds_scale`: metres -> normalised, and which trajectories
  the clip changed;
- :func:`traj_in_metres`: normalised -> metres and radians (the inverse where nothing was clipped);
- :func:`nearest_anchor`: the id of the nearest of K normalised anchors, the anchor id the data
  contract stores.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

_PIECE_ROWS = 512  # rows per (rows, K, T·dims) difference block: ~2.6 MB at K=64, T=20, xy


def in_robot_frame(
    x0_m: npt.ArrayLike, y0_m: npt.ArrayLike, yaw0_rad: npt.ArrayLike, x_m: npt.ArrayLike, y_m: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Odom-frame points (x, y) in the robot frame at pose (x0, y0, yaw0) (REP-103; arrays broadcast)."""
    c, s = np.cos(yaw0_rad), np.sin(yaw0_rad)
    dx, dy = np.asarray(x_m) - x0_m, np.asarray(y_m) - y0_m
    return c * dx + s * dy, -s * dx + c * dy


def relative_poses(
    x0_m: npt.ArrayLike,
    y0_m: npt.ArrayLike,
    yaw0_rad: npt.ArrayLike,
    x_m: npt.ArrayLike,
    y_m: npt.ArrayLike,
    yaw_rad: npt.ArrayLike,
) -> np.ndarray:
    """Odom-frame poses (x, y, yaw) in the robot frame at pose (x0, y0, yaw0): array (..., 3) of
    (dx, dy, dθ) with dθ = yaw - yaw0 (the caller keeps yaw continuous with yaw0)."""
    dx, dy = in_robot_frame(x0_m, y0_m, yaw0_rad, x_m, y_m)
    return np.stack([dx, dy, np.asarray(yaw_rad) - yaw0_rad], axis=-1)


def normalize_traj(traj_m: np.ndarray, scale_m: float) -> np.ndarray:
    """(..., T, 3) metres/radians -> normalised float64: dx, dy / scale_m clipped to [-1, 1]; dθ / π."""
    out = np.array(traj_m, np.float64)
    out[..., :2] = np.clip(out[..., :2] / scale_m, -1.0, 1.0)
    out[..., 2] /= np.pi
    return out


def exceeds_scale(traj_m: np.ndarray, scale_m: float) -> npt.NDArray[np.bool_] | np.bool_:
    """Whether :func:`normalize_traj` clips each (T, 3) trajectory of ``traj_m`` (..., T, 3): some
    |dx| or |dy| / scale_m > 1; bool (...), a numpy bool for a single trajectory."""
    return (np.abs(np.asarray(traj_m, np.float64)[..., :2] / scale_m) > 1.0).any(axis=(-2, -1))


def traj_in_metres(traj_norm: np.ndarray, scale_m: float) -> np.ndarray:
    """(..., T, 3) normalised -> float64 metres and radians: xy * scale_m, dθ * π. Raises
    ValueError unless ``scale_m`` is a positive finite number."""
    if not (scale_m > 0 and math.isfinite(scale_m)):
        raise ValueError(f"scale must be a positive number of metres, got {scale_m}")
    out = np.array(traj_norm, dtype=np.float64)
    out[..., :2] *= scale_m
    out[..., 2] *= np.pi
    return out


def nearest_anchor(
    traj_norm: np.ndarray, anchors_norm: np.ndarray, use_yaw: bool = False, valid: np.ndarray | None = None
) -> np.ndarray:
    """Id of the nearest anchor of each trajectory: intp (N,).

    ``traj_norm``: (N, T, 3) and ``anchors_norm``: (K, T, 3), both normalised; ``valid``: (N, T)
    bool, the waypoints that count (None: all). Distance: squared Euclidean over the normalised
    xy of the counted waypoints (plus dθ/π when ``use_yaw``), the anchor clustering's metric,
    computed as a direct difference (no |x|² - 2x·a + |a|² expansion, whose cancellation could
    flip near ties); ties go to the lower id. Raises ValueError on shapes that do not match."""
    dims = 3 if use_yaw else 2
    traj = np.asarray(traj_norm, np.float64)
    anchors = np.asarray(anchors_norm, np.float64)
    if anchors.ndim != 3 or anchors.shape[2] != 3 or len(anchors) == 0 or traj.shape[1:] != anchors.shape[1:]:
        raise ValueError(f"anchors must be (K, T, 3) with K >= 1 for trajectories {traj.shape}, got {anchors.shape}")
    x = traj[..., :dims].reshape(len(traj), -1)
    a = anchors[..., :dims].reshape(len(anchors), -1)
    # Uncounted waypoints weigh 0 in every anchor's distance (the same 0 for each, so no bias).
    w = None if valid is None else np.repeat(np.asarray(valid, bool).reshape(traj.shape[:2]), dims, axis=1)
    out = np.empty(len(x), np.intp)
    for s in range(0, len(x), _PIECE_ROWS):
        d2 = (x[s : s + _PIECE_ROWS, None, :] - a[None]) ** 2
        if w is not None:
            d2 = d2 * w[s : s + _PIECE_ROWS, None, :]
        out[s : s + _PIECE_ROWS] = d2.sum(axis=2).argmin(axis=1)
    return out
