"""Open-loop trajectory metrics: pure numpy over arrays, per sample, then aggregated per group.

Inputs (every function): ``truth`` (N, T, 3) and ``candidates`` (N, K, T, 3) of (dx, dy, dθ) in the
robot frame at the sample's tick t (REP-103: x forward, y left, θ counter-clockwise), metres,
metres, radians, waypoint j at t + (j+1)/5 s (T = 20: 4 s); ``scores`` (N, K) finite floats,
higher = more confident; ``speed_mps`` (N,) the robot's speed at t (>= 0). Ties in an argmin or
argmax go to the lowest candidate index. Definitions (d_kj = ||xy_kj - xy_j||, metres):

- **ADE_k** = mean_j d_kj; **FDE_k** = d_kT. **minADE_K** = min_k ADE_k and **minFDE_K** =
  min_k FDE_k, each minimised on its own: the definitions of the Waymo Open Motion Dataset
  (waymo-open-dataset ``motion_metrics.cc`` ``ComputeMinAverageDisplacement``) and nuScenes
  prediction (``minADE_k``, ``minFDE_k``); Argoverse 1 instead takes the ADE of the min-FDE
  trajectory (Chang et al., CVPR 2019).
- **L2** = ADE of the top-scored candidate: the planning L2 averaged over the whole horizon (the
  ST-P3 / VAD "average L2" convention, here over the 20 waypoints to 4 s; UniAD reports L2 at
  single horizons instead).
- **minMOE** (degrees): the orientation error of the best (min-ADE) candidate after CityWalker
  (Liu et al., CVPR 2025; ai4ce/CityWalker ``pl_modules/citywalker_module.py`` ``test_step``): per
  waypoint the angle between the predicted and the true waypoint seen from the robot at t,
  arccos(p̂·p / (max(|p̂|, ε)·max(|p|, ε))) with ε = 1e-8 (torch's ``cosine_similarity``; computed
  as atan2(|p̂×p|, p̂·p), the same angle without arccos's rounding near 0, and 90° for |p̂| < ε as
  the ε rule gives), its maximum over the waypoints (CityWalker's "MAOE": the mean over samples of
  the per-sample maximum), counted only for samples whose true final waypoint is more than 1 m away
  (CityWalker's filter: a direction to a point under the robot is undefined); NaN for the others.
  Unlike CityWalker, true waypoints closer to the robot than :data:`MOE_MIN_WAYPOINT_M` (0.1 m) are
  left out of the maximum: their direction is undefined too (a robot starting from rest has
  waypoints of zero length, which the ε rule scores 90° even when predicted exactly).
- **Match** (Waymo ``IsMatch``): at the horizon T the candidate's xy error, rotated into the
  true pose's frame at T (by -dθ_T), splits into longitudinal (x) and lateral (y) parts; the
  candidate matches when |lateral| <= lateral_m·s and |longitudinal| <= longitudinal_m·s, s the
  speed scale (Waymo ``SpeedScaleFactor``): scale_lower below speed_lower_mps, scale_upper above
  speed_upper_mps, linear in between. Waymo evaluates at 3, 5 and 8 s; our one horizon is 4 s and
  takes Waymo's 3 s thresholds (lateral 1 m, longitudinal 2 m) with Waymo's speed scaling (0.5 up
  to 1.4 m/s, 1.0 from 11 m/s): a sidewalk robot (< 1.4 m/s) must come within 0.5 m laterally and
  1 m longitudinally at 4 s.
- **miss_rate** (Waymo ``ComputeMissRate``): share of samples none of whose K candidates match.
- **mAP** (Waymo ``ComputeMeanAveragePrecision`` and ``ComputeMapMetric``; Ettinger et al.,
  ICCV 2021): each sample's truth is put in a motion-type bucket (:func:`classify_motion`, Waymo
  ``ClassifyTrack``, right U-turns binned with right turns). Its candidates in descending score
  order each give one (score, true positive) pair: true only for the first matching one, every
  later match is a false positive. Per bucket the pairs of all its samples are sorted by score
  (false positives first among equal scores), precision and recall are taken at every rank
  (recall over the bucket's number of samples), and AP is the area under the precision envelope
  (at each recall the highest precision at that recall or beyond); mAP is the mean AP over the
  buckets that hold samples. Scores are compared across samples as they are (Waymo does not
  normalise them for mAP), so equal scores everywhere (a K=1 predictor) give AP = recall².
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from fleetdata.schemas.tables import WAYPOINT_HZ

ORIENTATION_EPS = 1e-8  # torch.nn.functional.cosine_similarity's default eps, as CityWalker computes it
MOE_MIN_FINAL_M = 1.0  # CityWalker counts the orientation error only beyond this true final distance
# True waypoints nearer than this have no direction (module docstring): left out of the maximum. The first
# waypoint (0.2 s) of a robot moving at 0.5 m/s or more lies beyond it.
MOE_MIN_WAYPOINT_M = 0.1

# Waymo ClassifyTrack's constants (vehicle scale, applied unchanged to the 4 s horizon).
STATIONARY_MAX_SPEED_MPS = 2.0
STATIONARY_MAX_DISPLACEMENT_M = 3.0
STRAIGHT_MAX_LATERAL_M = 2.5
STRAIGHT_MAX_ABS_HEADING_RAD = math.pi / 6.0
U_TURN_MAX_LONGITUDINAL_M = 0.0
# The buckets mAP averages over: Waymo's trajectory types with right U-turns binned as right turns.
MOTION_TYPES = ("stationary", "straight", "straight_left", "straight_right", "left_u_turn", "left_turn", "right_turn")


@dataclass(frozen=True)
class MatchThresholds:
    """When a candidate matches the truth at the horizon (Waymo ``MeasurementStepConfig`` and the
    speed scaling of ``MotionMetricsConfig``); defaults: Waymo's 3 s step and challenge scaling."""

    lateral_m: float = 1.0
    longitudinal_m: float = 2.0
    speed_lower_mps: float = 1.4
    speed_upper_mps: float = 11.0
    scale_lower: float = 0.5
    scale_upper: float = 1.0


WAYMO_3S = MatchThresholds()


def _check(truth: np.ndarray, candidates: np.ndarray, scores: np.ndarray | None = None) -> None:
    if truth.ndim != 3 or truth.shape[2] != 3 or candidates.ndim != 4:
        raise ValueError(f"truth must be (N, T, 3) and candidates (N, K, T, 3), got {truth.shape}, {candidates.shape}")
    n, t = truth.shape[:2]
    if candidates.shape[0] != n or candidates.shape[2:] != (t, 3) or candidates.shape[1] < 1:
        raise ValueError(f"candidates {candidates.shape} do not fit truth {truth.shape} (K >= 1 needed)")
    if scores is not None and scores.shape != candidates.shape[:2]:
        raise ValueError(f"scores must be (N, K) = {candidates.shape[:2]}, got {scores.shape}")


def displacement_errors(truth: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ADE, FDE) of every candidate, each (N, K) metres."""
    truth, candidates = np.asarray(truth, np.float64), np.asarray(candidates, np.float64)
    _check(truth, candidates)
    d = np.linalg.norm(candidates[..., :2] - truth[:, None, :, :2], axis=-1)  # (N, K, T)
    return d.mean(axis=2), d[:, :, -1]


def orientation_error_deg(truth: np.ndarray, traj: np.ndarray) -> np.ndarray:
    """CityWalker's orientation error of one trajectory per sample (``traj`` (N, T, 3)): the largest
    angle over the waypoints whose truth is at least :data:`MOE_MIN_WAYPOINT_M` from the robot
    between predicted and true waypoint directions, degrees (N,); NaN where the true final waypoint
    lies within 1 m of the robot (module docstring)."""
    p = np.asarray(truth, np.float64)[..., :2]
    q = np.asarray(traj, np.float64)[..., :2]
    cross = np.abs(p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0])
    angle = np.degrees(np.arctan2(cross, (p * q).sum(axis=-1)))
    angle = np.where(np.linalg.norm(q, axis=-1) < ORIENTATION_EPS, 90.0, angle)  # cos = 0 / ε²: 90°
    counted = np.linalg.norm(p, axis=-1) >= MOE_MIN_WAYPOINT_M
    worst = np.where(counted, angle, -np.inf).max(axis=1)
    # the final waypoint is counted wherever the sample is (it lies beyond 1 m), so worst is finite there
    return np.where(np.linalg.norm(p[:, -1], axis=-1) > MOE_MIN_FINAL_M, worst, np.nan)


def speed_scale(speed_mps: np.ndarray, th: MatchThresholds = WAYMO_3S) -> np.ndarray:
    """Waymo's threshold scale per sample (N,): piecewise linear in the speed at t."""
    frac = np.clip(
        (np.asarray(speed_mps, np.float64) - th.speed_lower_mps) / (th.speed_upper_mps - th.speed_lower_mps), 0, 1
    )
    return th.scale_lower + (th.scale_upper - th.scale_lower) * frac


def matches(
    truth: np.ndarray, candidates: np.ndarray, speed_mps: np.ndarray, th: MatchThresholds = WAYMO_3S
) -> np.ndarray:
    """Whether each candidate is within the speed-scaled lateral and longitudinal thresholds of the
    truth at the horizon, in the true pose's frame there: bool (N, K)."""
    truth, candidates = np.asarray(truth, np.float64), np.asarray(candidates, np.float64)
    _check(truth, candidates)
    err = candidates[:, :, -1, :2] - truth[:, None, -1, :2]  # (N, K, 2), robot frame at t
    c, s = np.cos(truth[:, -1, 2])[:, None], np.sin(truth[:, -1, 2])[:, None]
    longitudinal = c * err[..., 0] + s * err[..., 1]
    lateral = -s * err[..., 0] + c * err[..., 1]
    scale = speed_scale(speed_mps, th)[:, None]
    return (np.abs(lateral) <= th.lateral_m * scale) & (np.abs(longitudinal) <= th.longitudinal_m * scale)


def classify_motion(truth: np.ndarray, speed_mps: np.ndarray) -> np.ndarray:
    """Waymo ``ClassifyTrack`` of each true trajectory: index into :data:`MOTION_TYPES` (N,).

    Start: the robot at t (origin, heading 0, speed ``speed_mps``); end: the last waypoint, its
    speed the distance from the waypoint before over 1/5 s. Stationary when both speeds are under
    2 m/s and the end is within 3 m; else straight (left/right beyond 2.5 m lateral) when
    |dθ_T| < 30°; else a right (dy < 0) or left turn, a U-turn when the end lies behind (dx < 0),
    right U-turns binned with right turns."""
    truth = np.asarray(truth, np.float64)
    dx, dy = truth[:, -1, 0], truth[:, -1, 1]
    heading = np.angle(np.exp(1j * truth[:, -1, 2]))  # wrapped to (-π, π]
    end_speed = np.linalg.norm(truth[:, -1, :2] - truth[:, -2, :2], axis=-1) * WAYPOINT_HZ
    stationary = (np.maximum(np.asarray(speed_mps, np.float64), end_speed) < STATIONARY_MAX_SPEED_MPS) & (
        np.hypot(dx, dy) < STATIONARY_MAX_DISPLACEMENT_M
    )
    straight = np.abs(heading) < STRAIGHT_MAX_ABS_HEADING_RAD
    index = {name: i for i, name in enumerate(MOTION_TYPES)}
    turn = np.where(
        dy < 0,
        index["right_turn"],
        np.where(dx < U_TURN_MAX_LONGITUDINAL_M, index["left_u_turn"], index["left_turn"]),
    )
    side = np.where(dy < 0, index["straight_right"], index["straight_left"])
    kind = np.where(straight, np.where(np.abs(dy) < STRAIGHT_MAX_LATERAL_M, index["straight"], side), turn)
    return np.where(stationary, index["stationary"], kind).astype(np.intp)


def first_match_true_positives(match: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Waymo's true positives (N, K): in descending score order (stable) only a sample's first
    matching candidate is one; every other candidate is a false positive."""
    order = np.argsort(-np.asarray(scores, np.float64), axis=1, kind="stable")
    ranked = np.take_along_axis(np.asarray(match, bool), order, axis=1)
    first = ranked & (np.cumsum(ranked, axis=1) == 1)
    out = np.zeros_like(first)
    np.put_along_axis(out, order, first, axis=1)
    return out


def average_precision(scores: np.ndarray, true_positive: np.ndarray, n_objects: int) -> float:
    """Waymo's AP of pooled (score, true positive) pairs over ``n_objects`` objects: area under the
    precision envelope of the PR curve taken in descending score order, false positives first among
    equal scores (Waymo ``ComputePrCurve``, ``ComputeMeanAveragePrecision``); 0 without pairs."""
    scores, tp = np.asarray(scores, np.float64).ravel(), np.asarray(true_positive, bool).ravel()
    if scores.size == 0:
        return 0.0
    order = np.lexsort((tp, -scores))  # primary: score descending; then False before True
    cum = np.cumsum(tp[order])
    precision = cum / np.arange(1, cum.size + 1)
    recall = cum / n_objects
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float((envelope * np.diff(recall, prepend=0.0)).sum())


def mean_average_precision(motion_type: np.ndarray, scores: np.ndarray, true_positive: np.ndarray) -> float:
    """Waymo's mAP: mean of :func:`average_precision` over the motion-type buckets holding samples
    (``motion_type`` (N,), ``scores`` and ``true_positive`` (N, K)); NaN without samples."""
    motion_type = np.asarray(motion_type)
    aps = [
        average_precision(scores[motion_type == b], true_positive[motion_type == b], int((motion_type == b).sum()))
        for b in np.unique(motion_type)
    ]
    return float(np.mean(aps)) if aps else math.nan


@dataclass(frozen=True)
class SampleMetrics:
    """Per-sample values of N samples (module docstring): min_ade_m, min_fde_m, l2_m (N,) metres;
    min_moe_deg (N,) degrees, NaN where not counted; miss (N,) bool; motion_type (N,) index into
    :data:`MOTION_TYPES`; scores and true_positive (N, K): the inputs of mAP."""

    min_ade_m: np.ndarray
    min_fde_m: np.ndarray
    l2_m: np.ndarray
    min_moe_deg: np.ndarray
    miss: np.ndarray
    motion_type: np.ndarray
    scores: np.ndarray
    true_positive: np.ndarray

    def subset(self, mask: np.ndarray) -> SampleMetrics:
        return SampleMetrics(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})


def concat(parts: Sequence[SampleMetrics]) -> SampleMetrics:
    """The per-sample values of consecutive blocks of samples as one (same K in every block)."""
    return SampleMetrics(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(SampleMetrics)})


def per_sample(
    truth: np.ndarray,
    candidates: np.ndarray,
    scores: np.ndarray,
    speed_mps: np.ndarray,
    th: MatchThresholds = WAYMO_3S,
) -> SampleMetrics:
    """Every metric's per-sample value (module docstring for the definitions)."""
    truth, candidates = np.asarray(truth, np.float64), np.asarray(candidates, np.float64)
    scores = np.asarray(scores, np.float64)
    _check(truth, candidates, scores)
    if not np.isfinite(scores).all():
        raise ValueError("scores must be finite")
    ade, fde = displacement_errors(truth, candidates)
    rows = np.arange(len(truth))
    best = ade.argmin(axis=1)
    match = matches(truth, candidates, speed_mps, th)
    return SampleMetrics(
        min_ade_m=ade[rows, best],
        min_fde_m=fde.min(axis=1),
        l2_m=ade[rows, scores.argmax(axis=1)],
        min_moe_deg=orientation_error_deg(truth, candidates[rows, best]),
        miss=np.logical_not(match.any(axis=1)),
        motion_type=classify_motion(truth, speed_mps),
        scores=scores,
        true_positive=first_match_true_positives(match, scores),
    )


@dataclass(frozen=True)
class Summary:
    """Aggregates over n samples: means of the per-sample values (minMOE over its n_moe counted
    samples, None when none counts), the miss rate and Waymo's mAP. ``to_dict`` gives the report's
    keys (minADE, minFDE, L2 in metres; minMOE in degrees)."""

    min_ade_m: float
    min_fde_m: float
    l2_m: float
    min_moe_deg: float | None
    map: float
    miss_rate: float
    n: int
    n_moe: int

    def to_dict(self) -> dict:
        return {
            "minADE": self.min_ade_m,
            "minFDE": self.min_fde_m,
            "L2": self.l2_m,
            "minMOE": self.min_moe_deg,
            "mAP": self.map,
            "miss_rate": self.miss_rate,
            "n": self.n,
            "n_moe": self.n_moe,
        }


def summarize(m: SampleMetrics) -> Summary:
    """The aggregates of ``m``'s samples (at least one)."""
    n = len(m.min_ade_m)
    if n == 0:
        raise ValueError("no samples to summarise")
    counted = ~np.isnan(m.min_moe_deg)
    return Summary(
        min_ade_m=float(m.min_ade_m.mean()),
        min_fde_m=float(m.min_fde_m.mean()),
        l2_m=float(m.l2_m.mean()),
        min_moe_deg=float(m.min_moe_deg[counted].mean()) if counted.any() else None,
        map=mean_average_precision(m.motion_type, m.scores, m.true_positive),
        miss_rate=float(m.miss.mean()),
        n=n,
        n_moe=int(counted.sum()),
    )
