"""Trajectory geometry of preference pairs: pure functions on numpy arrays, no I/O.

Frames follow REP-103 (x forward, y left, θ counter-clockwise). A *trajectory* is the data
contract's 4 s horizon: 20 waypoints (dx, dy, dθ) at t+0.2 … t+4.0 s, in the robot frame at t
(metres, metres, radians; dθ continuous, i.e. unwrapped along the horizon). Times are integer
nanoseconds on the log's stamp clock.

- :func:`executed_trajectory`: x+ from an episode's 20 Hz timeline (the poses at ticks t+4k);
- :func:`human_waypoints` / :func:`mask_trajectory`: which of x+'s waypoints the human drove
  (those at or before the hand-back), and x+ with the others zeroed;
- :func:`plan_trajectory`: x- from a logged plan (odom-frame poses with times), linearly
  interpolated in x, y and unwrapped yaw at t+0.2k s;
- :func:`ade_m`: average displacement error between two trajectories (xy only; optionally over
  the waypoints of a mask).
"""

from __future__ import annotations

import numpy as np

from fleetdata.schemas.tables import HORIZON_WAYPOINTS, TICK_NS, WAYPOINT_STRIDE_TICKS
from fleetdata.schemas.trajectory import relative_poses

WAYPOINT_OFFSETS_NS = WAYPOINT_STRIDE_TICKS * TICK_NS * np.arange(1, HORIZON_WAYPOINTS + 1, dtype=np.int64)


def executed_trajectory(x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray, tick: int) -> np.ndarray:
    """x+: the timeline's poses at ticks tick+4, …, tick+80 in the robot frame at ``tick``; (20, 3).

    ``x_m``, ``y_m``, ``yaw_rad``: one episode's ticks 0..n-1 (odom frame, yaw unwrapped); the
    caller checks that tick+80 < n."""
    k = tick + WAYPOINT_STRIDE_TICKS * np.arange(1, HORIZON_WAYPOINTS + 1)
    return relative_poses(x_m[tick], y_m[tick], yaw_rad[tick], x_m[k], y_m[k], yaw_rad[k])


def human_waypoints(t_ns: int, hand_back_ns: int) -> np.ndarray:
    """Which of the 20 waypoints at t+0.2 … t+4.0 s lie at or before ``hand_back_ns``: bool (20,).

    The pose at the hand-back instant is still the human's doing; later ones are the policy's."""
    return t_ns + WAYPOINT_OFFSETS_NS <= hand_back_ns


def mask_trajectory(traj_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``traj_m`` (20, 3) with the waypoints where ``valid`` (20,) is false set to 0 (padding), so a
    reader that ignores the mask sees no motion the human did not drive."""
    return np.where(valid[:, None], traj_m, 0.0)


def plan_covers(plan_t_ns: np.ndarray, t_ns: int) -> bool:
    """Whether a plan's pose times span [t, t+4.0 s], so x- needs no extrapolation."""
    return len(plan_t_ns) >= 2 and plan_t_ns[0] <= t_ns and plan_t_ns[-1] >= t_ns + WAYPOINT_OFFSETS_NS[-1]


def plan_trajectory(
    plan_t_ns: np.ndarray,
    plan_x_m: np.ndarray,
    plan_y_m: np.ndarray,
    plan_yaw_rad: np.ndarray,
    t_ns: int,
    x0_m: float,
    y0_m: float,
    yaw0_rad: float,
) -> np.ndarray:
    """x-: the plan resampled at t+0.2 … t+4.0 s, in the robot frame at the pose (x0, y0, yaw0) the
    robot had at ``t_ns``; (20, 3).

    Plan poses are in the odom frame with strictly increasing times ``plan_t_ns`` that cover the
    horizon (:func:`plan_covers`); yaw may be wrapped. Between poses, x, y and the unwrapped yaw are
    interpolated linearly in time. dθ is continuous and starts from the plan's heading at t taken
    within ±π of ``yaw0_rad`` (headings read from quaternions lose whole turns)."""
    rel_s = (np.asarray(plan_t_ns, np.int64) - t_ns) * 1e-9  # relative first: epoch ns exceed float64 precision
    yaw = np.unwrap(np.asarray(plan_yaw_rad, np.float64))
    q_s = WAYPOINT_OFFSETS_NS * 1e-9
    x, y, th = (np.interp(q_s, rel_s, v) for v in (plan_x_m, plan_y_m, yaw))
    turns = np.round((np.interp(0.0, rel_s, yaw) - yaw0_rad) / (2 * np.pi))
    return relative_poses(x0_m, y0_m, yaw0_rad, x, y, th - 2 * np.pi * turns)


def ade_m(a: np.ndarray, b: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Average displacement error: mean over waypoints (those where ``valid`` (20,) is true, at least
    one; every one without it) of the xy distance between two (20, 3)."""
    d = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])
    return float(d.mean() if valid is None else d[valid].mean())
