"""Synthetic normalised 4 s trajectories for benchmarks and tests.

Contract: ``synthetic_trajectories(n, seed, dtype=float64)`` returns an array (n, 20, 3) of
waypoints (dx, dy, dθ) in the robot frame at t (REP-103: x forward, y left, θ counter-clockwise),
5 Hz over 4 s, normalised like the pipeline does: xy divided by ``scale_m`` (metres per unit), dθ
divided by π, both clipped to [-1, 1]. The same (n, seed, scale_m) gives the same array bitwise;
with ``dtype=float32`` it is that float64 array rounded to float32 (the samples' own dtype).

The motion model is a unicycle with per-sample speed, acceleration and curvature (straight lines,
gentle and sharp arcs, turn-in-place) plus a share of exact stops, which makes duplicate rows (the
tie case the constrained assignment has to handle exactly).

Memory: the per-sample parameters (about 70 bytes a sample) are drawn at once, so the random
stream does not depend on chunking; the waypoints are computed ``GEN_ROWS`` samples at a time
into the output, so 2e7 float32 samples need about 6 GB instead of tens.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HORIZON_STEPS = 20
DT_S = 0.2
DEFAULT_SCALE_M = 6.0
GEN_ROWS = 262_144  # samples whose waypoints are computed together (float64 temporaries)


@dataclass(frozen=True)
class _Params:
    """Per-sample motion parameters (n,): initial speed (m/s), acceleration (m/s^2), curvature
    (1/m), in-place yaw rate (rad/s) and whether the sample is an exact stop."""

    speed0: np.ndarray
    accel: np.ndarray
    curv: np.ndarray
    yaw_rate: np.ndarray
    stopped: np.ndarray


def _draw(n: int, seed: int, stop_share: float) -> _Params:
    """All random draws, in one fixed order from one Generator."""
    rng = np.random.default_rng(seed)
    speed0 = rng.lognormal(mean=np.log(1.1), sigma=0.35, size=n)
    accel = rng.normal(0.0, 0.15, size=n)
    kind = rng.choice(4, size=n, p=[0.45, 0.35, 0.15, 0.05])
    curv = np.select(
        [kind == 0, kind == 1, kind == 2],
        [rng.normal(0.0, 0.02, n), rng.normal(0.0, 0.2, n), rng.normal(0.0, 0.6, n)],
        default=0.0,
    )
    yaw_rate = np.where(kind == 3, rng.normal(0.0, 0.4, n), 0.0)
    speed0 = np.where(kind == 3, 0.05 * speed0, speed0)
    stopped = rng.random(n) < stop_share
    return _Params(speed0, accel, curv, yaw_rate, stopped)


def _waypoints(p: _Params, sl: slice, scale_m: float) -> np.ndarray:
    """Normalised float64 waypoints (m, 20, 3) of the samples ``sl`` (row-wise operations only,
    so a sample's waypoints do not depend on the chunk it is computed in)."""
    t = DT_S * np.arange(1, HORIZON_STEPS + 1)
    speed = np.clip(p.speed0[sl, None] + p.accel[sl, None] * t[None, :], 0.0, None)
    ds = speed * DT_S
    dtheta = p.curv[sl, None] * ds + p.yaw_rate[sl, None] * DT_S
    theta = np.cumsum(dtheta, axis=1)
    heading_mid = theta - 0.5 * dtheta  # midpoint rule keeps arcs smooth at 5 Hz
    x = np.cumsum(ds * np.cos(heading_mid), axis=1)
    y = np.cumsum(ds * np.sin(heading_mid), axis=1)
    traj = np.stack([x, y, theta], axis=-1)
    traj[p.stopped[sl]] = 0.0
    out = np.empty_like(traj)
    out[..., :2] = np.clip(traj[..., :2] / scale_m, -1.0, 1.0)
    out[..., 2] = np.clip(traj[..., 2] / np.pi, -1.0, 1.0)
    return out


def synthetic_trajectories(
    n: int,
    seed: int = 0,
    scale_m: float = DEFAULT_SCALE_M,
    stop_share: float = 0.08,
    dtype: type = np.float64,
) -> np.ndarray:
    """Generate ``n`` smooth normalised trajectories, shape (n, 20, 3), of ``dtype``."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    params = _draw(n, seed, stop_share)
    out: np.ndarray = np.empty((n, HORIZON_STEPS, 3), dtype=dtype)
    for s in range(0, n, GEN_ROWS):
        sl = slice(s, min(s + GEN_ROWS, n))
        out[sl] = _waypoints(params, sl, scale_m)
    return out
