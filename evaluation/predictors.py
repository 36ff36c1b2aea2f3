"""Reference predictors that calibrate the open-loop metrics: (candidates, scores) per sample.

Every predictor maps :class:`~fleetdata.evaluation.samples.EvalSamples` (and, for the anchor
ones, the build's anchors) to a :class:`Prediction`: candidates (N, K, 20, 3) of (dx, dy, dθ) in
the robot frame at t, metres/metres/radians, waypoints at t+0.2..t+4.0 s; scores (N, K).
``PREDICTORS[name](build)`` reads what one needs from the build and returns it.

- ``constant_velocity`` (K=1): the unicycle (v, ω) of the last context interval (``vo[9]``, the
  motion from tick t-s to t, s = context_stride, over s/20 s: ω = dθ/Δt, v the arc length over
  Δt, negative when the chord points backwards) rolled forward exactly (constant-curvature arcs)
  to the 20 waypoint times.
- ``nearest_anchor`` (K=1): the oracle: the anchor nearest to the sample's own truth by the rule
  the anchor stage assigns samples with (:func:`fleetdata.schemas.trajectory.nearest_anchor` over
  ``traj_norm``, xy or xyθ as ``anchors.json`` says), in metres with the sample's scale: the
  upper bound of any method that outputs one anchor.
- ``anchor_prior`` (K = number of anchors): every anchor in metres, scored by its share of the
  train split's assignment (``anchors/assignment.parquet`` rows of train episodes).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from fleetdata.schemas import layout
from fleetdata.schemas.tables import FITTED_SPLITS, HORIZON_WAYPOINTS, TICK_HZ, WAYPOINT_HZ
from fleetdata.schemas.trajectory import nearest_anchor, traj_in_metres

from .samples import EvalSamples, episode_splits


@dataclass(frozen=True)
class Prediction:
    """candidates (N, K, T, 3) float64 m/m/rad in the robot frame at t; scores (N, K) float64."""

    candidates: np.ndarray
    scores: np.ndarray


def current_motion(vo: np.ndarray, context_stride: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(v_mps, w_radps) (N,) of the unicycle that drives the last context interval ``vo[:, -1]``
    (from tick t-s to t, s = ``context_stride`` ticks) on one constant-curvature arc."""
    last = np.asarray(vo, np.float64)[:, -1]
    dt_s = np.asarray(context_stride, np.float64) / TICK_HZ
    dtheta = last[:, 2]
    chord = np.hypot(last[:, 0], last[:, 1])
    # arc / chord = (φ/2) / sin(φ/2) on a circle turning by φ; np.sinc(x) = sin(πx)/(πx).
    arc = chord / np.sinc(dtheta / (2 * np.pi))
    return np.where(last[:, 0] < 0, -arc, arc) / dt_s, dtheta / dt_s


def unicycle_rollout(v_mps: np.ndarray, w_radps: np.ndarray, horizon: int = HORIZON_WAYPOINTS) -> np.ndarray:
    """Poses (N, horizon, 3) at t + (j+1)/5 s of a unicycle starting at the origin with constant
    (v, ω): x = v sin(ωτ)/ω, y = v (1 - cos(ωτ))/ω, θ = ωτ (the straight line when ω = 0)."""
    tau = np.arange(1, horizon + 1) / WAYPOINT_HZ
    v = np.asarray(v_mps, np.float64)[:, None]
    a = np.asarray(w_radps, np.float64)[:, None] * tau  # heading at each waypoint
    s = v * tau  # distance along the arc
    # sin(a)/a and (1 - cos a)/a = sin(a/2)·sinc(a/2): finite at a = 0.
    x = s * np.sinc(a / np.pi)
    y = s * np.sin(a / 2) * np.sinc(a / (2 * np.pi))
    return np.stack([x, y, a], axis=-1)


def constant_velocity(samples: EvalSamples) -> Prediction:
    """K=1: the last context interval's (v, ω) rolled forward (module docstring); score 1."""
    v, w = current_motion(samples.vo, samples.context_stride)
    return Prediction(unicycle_rollout(v, w)[:, None], np.ones((len(samples), 1)))


def anchors_by_scale(anchors_norm: np.ndarray, scale_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((S, K, T, 3) the normalised anchors (K, T, 3) in metres and radians at each of the S distinct
    scales, (N,) each sample's index into it): one scale per dataset, a handful of conversions."""
    scales, which = np.unique(scale_m, return_inverse=True)
    metres = [traj_in_metres(anchors_norm, float(s)) for s in scales]
    return np.array(metres).reshape(len(scales), *np.shape(anchors_norm)), which  # S = 0 for no samples


def nearest_anchor_oracle(samples: EvalSamples, anchors_norm: np.ndarray, use_yaw: bool) -> Prediction:
    """K=1: the anchor (K_a, T, 3 normalised) the assignment rule gives each sample's traj_norm, in
    metres at its scale; score 1."""
    ids = nearest_anchor(samples.traj_norm, anchors_norm, use_yaw)
    metres, which = anchors_by_scale(anchors_norm, samples.scale_m)
    return Prediction(metres[which, ids][:, None], np.ones((len(samples), 1)))


def anchor_prior(samples: EvalSamples, anchors_norm: np.ndarray, frequency: np.ndarray) -> Prediction:
    """K = every anchor, in metres at each sample's scale, scored by ``frequency`` (K,)."""
    scores = np.broadcast_to(np.asarray(frequency, np.float64), (len(samples), len(anchors_norm))).copy()
    metres, which = anchors_by_scale(anchors_norm, samples.scale_m)
    return Prediction(metres[which], scores)


def read_anchors(build: Path) -> tuple[np.ndarray, bool]:
    """The build's normalised anchors (K, T, 3) and whether they were fitted with θ (``dims``)."""
    build = Path(build)
    if not (build / layout.ANCHORS_META).exists():
        raise ValueError(f"{build}: no anchors ({layout.ANCHORS_META}): build the anchors stage first")
    meta = json.loads((build / layout.ANCHORS_META).read_text())
    return np.load(build / layout.ANCHORS), meta["dims"] == "xy_theta"


def train_frequency(build: Path, k: int) -> np.ndarray:
    """(k,) each anchor's share of the train split's samples in ``anchors/assignment.parquet``.
    Raises ValueError when the assignment holds no train sample."""
    build = Path(build)
    table = pq.read_table(build / layout.ANCHOR_ASSIGNMENT, columns=["episode_id", "anchor_id"])
    splits = episode_splits(build)
    train = np.array([splits.get(e) in FITTED_SPLITS for e in table.column("episode_id").to_pylist()], bool)
    ids = table.column("anchor_id").to_numpy()[train]
    if len(ids) == 0:
        raise ValueError(f"{build / layout.ANCHOR_ASSIGNMENT}: no sample of the train split to score anchors by")
    return np.bincount(ids, minlength=k) / len(ids)


Predictor = Callable[[EvalSamples], Prediction]


def _nearest_anchor(build: Path) -> Predictor:
    anchors, use_yaw = read_anchors(build)
    return lambda samples: nearest_anchor_oracle(samples, anchors, use_yaw)


def _anchor_prior(build: Path) -> Predictor:
    anchors, _ = read_anchors(build)
    frequency = train_frequency(build, len(anchors))
    return lambda samples: anchor_prior(samples, anchors, frequency)


# name -> a function of the build that reads what the predictor needs once and returns it, so a
# split can be predicted block by block.
PREDICTORS: dict[str, Callable[[Path], Predictor]] = {
    "constant_velocity": lambda build: constant_velocity,
    "nearest_anchor": _nearest_anchor,
    "anchor_prior": _anchor_prior,
}
