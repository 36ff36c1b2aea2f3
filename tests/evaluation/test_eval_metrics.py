"""Open-loop metrics against hand-computed cases (the arithmetic is written out beside each value),
the Waymo AP against a transcription of Waymo's own loop, and the reference predictors' motion model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetdata.evaluation import metrics as M
from fleetdata.evaluation.predictors import current_motion, unicycle_rollout
from fleetdata.schemas.shard_format import sample_key

T = 20
STRAIGHT_10CM = np.stack([0.1 * np.arange(1, T + 1), np.zeros(T), np.zeros(T)], axis=1)  # x_j = 0.1 (j+1) m


def offset_y(traj: np.ndarray, dy: np.ndarray | float) -> np.ndarray:
    out = traj.copy()
    out[:, 1] += dy
    return out


def two_samples() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2 samples, K=2, both with the truth STRAIGHT_10CM (final point (2, 0) m).
    sample 0: A = truth + 0.5 m in y everywhere (ADE 0.5, FDE 0.5);
              B = truth + 3.0 m in y on waypoints 0..9, + 0 on 10..19 (ADE 10·3/20 = 1.5, FDE 0).
    sample 1: A = truth + 2 m (ADE 2, FDE 2); B = truth + 1 m (ADE 1, FDE 1).
    scores: sample 0 (0.2, 0.8) -> top B; sample 1 (0.9, 0.1) -> top A."""
    truth = np.stack([STRAIGHT_10CM, STRAIGHT_10CM])
    b0 = offset_y(STRAIGHT_10CM, np.r_[np.full(10, 3.0), np.zeros(10)])
    candidates = np.stack(
        [
            [offset_y(STRAIGHT_10CM, 0.5), b0],
            [offset_y(STRAIGHT_10CM, 2.0), offset_y(STRAIGHT_10CM, 1.0)],
        ]
    )
    scores = np.array([[0.2, 0.8], [0.9, 0.1]])
    return truth, candidates, scores


def test_displacement_errors_by_hand():
    truth, candidates, _ = two_samples()
    ade, fde = M.displacement_errors(truth, candidates)
    np.testing.assert_allclose(ade, [[0.5, 1.5], [2.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(fde, [[0.5, 0.0], [2.0, 1.0]], atol=1e-12)


def test_every_metric_of_two_samples_by_hand():
    truth, candidates, scores = two_samples()
    m = M.per_sample(truth, candidates, scores, speed_mps=np.zeros(2))
    # minADE: min(0.5, 1.5) = 0.5 and min(2, 1) = 1; minFDE minimised on its own: min(0.5, 0) = 0 and 1
    # (Argoverse's ADE-of-the-min-FDE-trajectory would give 1.5 for sample 0).
    np.testing.assert_allclose(m.min_ade_m, [0.5, 1.0], atol=1e-12)
    np.testing.assert_allclose(m.min_fde_m, [0.0, 1.0], atol=1e-12)
    # L2: the top-scored candidate's ADE: B of sample 0 (1.5), A of sample 1 (2.0).
    np.testing.assert_allclose(m.l2_m, [1.5, 2.0], atol=1e-12)
    # minMOE: the min-ADE candidate is offset sideways by c (0.5, then 1.0 m); the angle at waypoint j
    # is atan(c / (0.1 (j+1))), largest at j = 0: atan(5) and atan(10). Both truths end 2 m > 1 m away.
    np.testing.assert_allclose(m.min_moe_deg, [math.degrees(math.atan(5)), math.degrees(math.atan(10))])
    # Matching at speed 0: scale 0.5, so lateral <= 1·0.5 = 0.5 m and longitudinal <= 2·0.5 = 1 m.
    # sample 0: A is 0.5 m lateral (a match: the bound counts), B 0 m (a match); sample 1: 2 m and 1 m
    # lateral: no match -> miss.
    assert m.miss.tolist() == [False, True]
    # Both truths: end speed 0.1 m / 0.2 s = 0.5 m/s < 2, end 2 m < 3 m: stationary.
    assert [M.MOTION_TYPES[i] for i in m.motion_type] == ["stationary", "stationary"]
    # True positives: sample 0 in score order B (0.8, match: TP), A (0.2, match but not the first: FP);
    # sample 1: no match, both FP.
    assert m.true_positive.tolist() == [[False, True], [False, False]]
    s = M.summarize(m).to_dict()
    assert s["minADE"] == pytest.approx((0.5 + 1.0) / 2)
    assert s["minFDE"] == pytest.approx((0.0 + 1.0) / 2)
    assert s["L2"] == pytest.approx((1.5 + 2.0) / 2)
    assert s["minMOE"] == pytest.approx((math.degrees(math.atan(5)) + math.degrees(math.atan(10))) / 2)
    assert s["miss_rate"] == 0.5 and s["n"] == 2 and s["n_moe"] == 2
    # mAP, one bucket, 2 objects; pairs by score: 0.9 F (P 0, R 0), 0.8 T (P 1/2, R 1/2), 0.2 F (P 1/3),
    # 0.1 F (P 1/4); envelope at the one recall step (0 -> 1/2) is 1/2: AP = 1/2 · 1/2 = 1/4.
    assert s["mAP"] == pytest.approx(0.25)


def test_orientation_error_filter_and_zero_vectors():
    # Prediction rotated 30° about the robot: 30° at every waypoint.
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    rotated = STRAIGHT_10CM.copy()
    rotated[:, 0], rotated[:, 1] = c * STRAIGHT_10CM[:, 0], s * STRAIGHT_10CM[:, 0]
    # One waypoint (j = 4, truth (0.5, 0)) predicted at (0.5, 0.5): 45°, the maximum.
    one_off = STRAIGHT_10CM.copy()
    one_off[4, 1] = 0.5
    # A prediction at the origin: cos = 0 / eps² -> 0, so 90° (torch cosine_similarity's eps rule).
    zero = np.zeros_like(STRAIGHT_10CM)
    short = STRAIGHT_10CM * [0.4, 1, 1]  # truth ends 0.8 m away: not counted (CityWalker's > 1 m)
    truth = np.stack([STRAIGHT_10CM, STRAIGHT_10CM, STRAIGHT_10CM, short])
    got = M.orientation_error_deg(truth, np.stack([rotated, one_off, zero, short]))
    np.testing.assert_allclose(got[:3], [30.0, 45.0, 90.0], atol=1e-9)
    assert math.isnan(got[3])


def test_waypoints_too_near_the_robot_have_no_orientation_error():
    """A robot starting from rest: its first 5 true waypoints are the origin, then it drives off. The
    truth itself scores 0 everywhere (the zero-length waypoints would score 90° by the ε rule); an
    error at a skipped waypoint does not count, one at a counted waypoint does."""
    start = STRAIGHT_10CM.copy()
    start[:5] = 0.0
    start[5, 0] = 0.05  # waypoint 6: 5 cm (skipped); then 0.1 m (counted) ... 1.4 m (> 1 m: the sample counts)
    start[6:, 0] = 0.1 * np.arange(1, T - 5)
    m = M.per_sample(start[None], start[None, None], np.ones((1, 1)), np.zeros(1))
    assert m.min_moe_deg.tolist() == [0.0] and m.min_ade_m.tolist() == [0.0]
    skipped = start.copy()
    skipped[5, 1] = 0.05  # 45° off, at the 5 cm waypoint
    counted = start.copy()
    counted[6, 1] = 0.1  # 45° off, at the 10 cm waypoint
    got = M.orientation_error_deg(np.stack([start, start]), np.stack([skipped, counted]))
    np.testing.assert_allclose(got, [0.0, 45.0], atol=1e-12)
    assert M.MOE_MIN_WAYPOINT_M == 0.1


def test_min_moe_is_the_min_ade_candidates_and_none_when_nothing_counts():
    # K=2: candidate 0 is the truth +0.3 m sideways (ADE 0.3, angle atan(3) at j = 0); candidate 1 is
    # the truth stretched by 2 (ADE mean_j 0.1 (j+1) = 1.05, angle 0): minMOE follows candidate 0.
    truth = STRAIGHT_10CM[None]
    cands = np.stack([offset_y(STRAIGHT_10CM, 0.3), STRAIGHT_10CM * [2, 1, 1]])[None]
    m = M.per_sample(truth, cands, np.array([[0.0, 1.0]]), np.zeros(1))
    assert m.min_ade_m[0] == pytest.approx(0.3)
    assert m.min_moe_deg[0] == pytest.approx(math.degrees(math.atan(3)))
    short = (STRAIGHT_10CM * [0.4, 1, 1])[None]
    assert M.summarize(M.per_sample(short, short[:, None], np.ones((1, 1)), np.zeros(1))).min_moe_deg is None


def test_match_thresholds_scale_with_speed_and_turn_with_the_true_heading():
    truth = np.zeros((1, T, 3))
    truth[0, -1] = (4.0, 0.0, 0.0)
    cand = np.zeros((1, 3, T, 3))
    cand[0, :, -1, :2] = [(4.9, 0.4), (4.0, 0.6), (4.0, 0.74)]
    # speed 1 m/s < 1.4: scale 0.5 -> lateral 0.5, longitudinal 1.0: (0.9, 0.4) in, 0.6 and 0.74 out.
    assert M.matches(truth, cand, np.array([1.0])).tolist() == [[True, False, False]]
    # speed 6.2 m/s: (6.2 - 1.4) / (11 - 1.4) = 0.5 of the way: scale 0.75 -> lateral 0.75: all in.
    assert M.speed_scale(np.array([6.2]))[0] == pytest.approx(0.75)
    assert M.matches(truth, cand, np.array([6.2])).tolist() == [[True, True, True]]
    # speed 20 m/s: scale 1.0 (the upper bound).
    assert M.speed_scale(np.array([20.0]))[0] == 1.0
    # The true pose at 4 s heads +90°: in its frame the error (0.9, 0.4) of the robot frame at t is
    # longitudinal 0.4 and lateral -0.9 (out: 0.9 > 0.5), the errors (0, 0.6) and (0, 0.74) are purely
    # longitudinal (in: <= 1.0).
    truth[0, -1, 2] = math.pi / 2
    assert M.matches(truth, cand, np.array([1.0])).tolist() == [[False, True, True]]


@pytest.mark.parametrize(
    "end, speed, kind",
    [
        ((0.0, 0.0, 0.0), 0.0, "stationary"),
        ((12.0, 0.0, 0.0), 3.0, "straight"),
        ((12.0, 3.0, 0.0), 3.0, "straight_left"),  # |dy| 3 > 2.5 with |dθ| < 30°
        ((12.0, -3.0, 0.1), 3.0, "straight_right"),
        ((12.0, 0.0, 2 * math.pi + 0.1), 3.0, "straight"),  # headings are wrapped first
        ((8.0, 6.0, math.pi / 2), 3.0, "left_turn"),
        ((8.0, -6.0, -math.pi / 2), 3.0, "right_turn"),
        ((-1.0, 4.0, math.pi), 3.0, "left_u_turn"),
        ((-1.0, -4.0, -math.pi), 3.0, "right_turn"),  # right U-turns are binned with right turns
        ((2.0, 0.0, 0.0), 2.5, "straight"),  # within 3 m but starting at 2.5 m/s >= 2: not stationary
    ],
)
def test_waymo_motion_types(end, speed, kind):
    truth = np.zeros((1, T, 3))
    truth[0, -1] = end
    truth[0, -2, :2] = end[:2]  # end speed 0: the start speed decides
    assert M.MOTION_TYPES[M.classify_motion(truth, np.array([speed]))[0]] == kind


def test_only_the_highest_scored_match_is_a_true_positive():
    match = np.array([[True, False, True], [False, True, True]])
    scores = np.array([[0.1, 0.5, 0.9], [0.3, 0.3, 0.2]])  # ties keep candidate order
    assert M.first_match_true_positives(match, scores).tolist() == [[False, False, True], [False, True, False]]


def test_average_precision_by_hand():
    # Pairs (0.9 T), (0.8 F), (0.7 T), (0.6 F) over 3 objects:
    #   P = 1, 1/2, 2/3, 1/2;  R = 1/3, 1/3, 2/3, 2/3;  envelope = 1, 2/3, 2/3, 1/2
    #   AP = 1 · 1/3 + 2/3 · (2/3 - 1/3) = 1/3 + 2/9 = 5/9
    scores, tp = np.array([0.9, 0.8, 0.7, 0.6]), np.array([True, False, True, False])
    assert M.average_precision(scores, tp, 3) == pytest.approx(5 / 9)
    # Equal scores: false positives first: F (P 0, R 0), T (P 1/2, R 1): AP = 1/2, not 1.
    assert M.average_precision(np.array([0.5, 0.5]), np.array([True, False]), 1) == pytest.approx(0.5)
    # K=1 with one score everywhere, 3 of 4 matched: F, T, T, T -> P 0, 1/2, 2/3, 3/4 and envelope 3/4
    # at each recall step of 1/4: AP = 3/4 · 3/4 = (1 - miss rate)².
    assert M.average_precision(np.ones(4), np.array([True, True, False, True]), 4) == pytest.approx(9 / 16)
    assert M.average_precision(np.empty(0), np.empty(0, bool), 2) == 0.0


def test_map_is_the_mean_over_buckets_holding_samples():
    # Bucket 0: (0.9 T), (0.4 F) over 2 objects: P 1, 1/2; R 1/2, 1/2: AP = 1/2.
    # Bucket 1: (0.3 F) over 1 object: AP 0.  Five empty buckets do not count: mAP = (1/2 + 0) / 2.
    motion = np.array([0, 0, 1])
    scores = np.array([[0.9], [0.4], [0.3]])
    tp = np.array([[True], [False], [False]])
    assert M.mean_average_precision(motion, scores, tp) == pytest.approx(0.25)


def _waymo_ap(scores: np.ndarray, tp: np.ndarray, n_objects: int) -> float:
    """Waymo's ComputePrCurve + ComputeMeanAveragePrecision (motion_metrics.cc), transcribed loop by loop."""
    pairs = sorted(zip(scores, tp), key=lambda p: (-p[0], p[1]))
    curve, positives = [], 0
    for i, (_, is_tp) in enumerate(pairs):
        positives += is_tp
        curve.append((positives / (i + 1), positives / n_objects))
    highest, area = curve[-1], 0.0
    for precision, recall in reversed(curve):
        if precision > highest[0]:
            area += highest[0] * (highest[1] - recall)
            highest = (precision, recall)
    return area + highest[1] * highest[0]


def test_average_precision_equals_waymos_loop_on_random_pairs():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 30))
        scores = rng.integers(0, 5, n) / 4.0  # many ties
        tp = rng.random(n) < 0.4
        n_objects = int(tp.sum() + rng.integers(0, 5)) or 1
        assert M.average_precision(scores, tp, n_objects) == pytest.approx(_waymo_ap(scores, tp, n_objects), abs=1e-12)


def test_unicycle_rollout_by_hand():
    # v = 1 m/s, ω = 0: x_j = 0.2 (j+1), y = θ = 0.
    straight = unicycle_rollout(np.array([1.0]), np.array([0.0]))[0]
    np.testing.assert_allclose(straight, np.stack([0.2 * np.arange(1, T + 1), np.zeros(T), np.zeros(T)], 1))
    # v = 1 m/s, ω = π/2 rad/s: radius 2/π; at τ = 1 s (waypoint 4) a quarter circle: (2/π, 2/π, π/2);
    # at τ = 2 s (waypoint 9) a half circle: (0, 4/π, π).
    arc = unicycle_rollout(np.array([1.0]), np.array([math.pi / 2]))[0]
    np.testing.assert_allclose(arc[4], [2 / math.pi, 2 / math.pi, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(arc[9], [0.0, 4 / math.pi, math.pi], atol=1e-12)


def test_current_motion_inverts_an_arc():
    # The last context interval (stride 5: 0.25 s) driven at v = 1.2 m/s, ω = 0.3 rad/s: dθ = 0.075,
    # x = v/ω sin(dθ), y = v/ω (1 - cos dθ); and a reversal of 5 cm in one tick (v = -1 m/s).
    r = 1.2 / 0.3
    vo = np.zeros((2, 10, 3))
    vo[0, -1] = (r * math.sin(0.075), r * (1 - math.cos(0.075)), 0.075)
    vo[1, -1] = (-0.05, 0.0, 0.0)
    v, w = current_motion(vo, np.array([5, 1]))
    np.testing.assert_allclose(v, [1.2, -1.0], atol=1e-12)
    np.testing.assert_allclose(w, [0.3, 0.0], atol=1e-12)


def test_sample_key_is_the_chunk_key_form():
    assert sample_key("0044a2e39ba777c7", 42) == "0044a2e39ba777c7_000042"
    with pytest.raises(ValueError):
        sample_key("a.b", 1)
