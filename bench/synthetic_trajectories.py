"""Synthetic normalised 4 s trajectories for benchmarks and tests.

Contract: ``synthetic_trajectories(n, seed)`` returns a float64 array (n, 20, 3) of waypoints
(dx, dy, dθ) in the robot frame at t (REP-103: x forward, y left, θ counter-clockwise), 5 Hz
over 4 s, normalised like the pipeline does: xy divided by ``scale_m`` (metres per unit), dθ
divided by π, both clipped to [-1, 1]. The same (n, seed, scale_m) gives the same array bitwise.

The motion model is a unicycle with per-sample speed, acceleration and curvature (straight lines,
gentle and sharp arcs, turn-in-place) plus a share of exact stops, which makes duplicate rows (the
tie case the constrained assignment has to handle exactly).
"""

from __future__ import annotations

import numpy as np

HORIZON_STEPS = 20
DT_S = 0.2
DEFAULT_SCALE_M = 6.0


def synthetic_trajectories(
    n: int, seed: int = 0, scale_m: float = DEFAULT_SCALE_M, stop_share: float = 0.08
) -> np.ndarray:
    """Generate ``n`` smooth normalised trajectories, shape (n, 20, 3), float64."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    speed0 = rng.lognormal(mean=np.log(1.1), sigma=0.35, size=n)  # m/s
    accel = rng.normal(0.0, 0.15, size=n)  # m/s^2
    kind = rng.choice(4, size=n, p=[0.45, 0.35, 0.15, 0.05])
    curv = np.select(  # 1/m
        [kind == 0, kind == 1, kind == 2],
        [rng.normal(0.0, 0.02, n), rng.normal(0.0, 0.2, n), rng.normal(0.0, 0.6, n)],
        default=0.0,
    )
    yaw_rate_inplace = np.where(kind == 3, rng.normal(0.0, 0.4, n), 0.0)  # rad/s
    speed0 = np.where(kind == 3, 0.05 * speed0, speed0)
    stopped = rng.random(n) < stop_share

    t = DT_S * np.arange(1, HORIZON_STEPS + 1)
    speed = np.clip(speed0[:, None] + accel[:, None] * t[None, :], 0.0, None)
    ds = speed * DT_S
    dtheta = curv[:, None] * ds + yaw_rate_inplace[:, None] * DT_S
    theta = np.cumsum(dtheta, axis=1)
    heading_mid = theta - 0.5 * dtheta  # midpoint rule keeps arcs smooth at 5 Hz
    x = np.cumsum(ds * np.cos(heading_mid), axis=1)
    y = np.cumsum(ds * np.sin(heading_mid), axis=1)

    traj = np.stack([x, y, theta], axis=-1)
    traj[stopped] = 0.0
    out = np.empty_like(traj)
    out[..., :2] = np.clip(traj[..., :2] / scale_m, -1.0, 1.0)
    out[..., 2] = np.clip(traj[..., 2] / np.pi, -1.0, 1.0)
    return out
