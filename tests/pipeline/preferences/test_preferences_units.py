"""Pure parts of the preferences stage: debouncing, the streaming plan filter, trajectory geometry,
anchor assignment and statistics (property tests against simple references)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetdata.pipeline.preferences.interventions import (
    detect_interventions,
)
from fleetdata.pipeline.preferences.read import Plan, PlanKeeper
from fleetdata.pipeline.preferences.stage import PreferenceConfig
from fleetdata.pipeline.preferences.traj import (
    ade_m,
    executed_trajectory,
    human_waypoints,
    mask_trajectory,
    plan_covers,
    plan_trajectory,
)
from fleetdata.schemas.tables import INTERVENTIONS
from fleetdata.schemas.trajectory import nearest_anchor, normalize_traj
from fleetdata.schemas.validate import conform

PERIOD_NS = 100_000_000  # the fleet's control topic runs at 10 Hz
T0 = 1_780_000_000_000_000_000


@st.composite
def control_logs(draw):
    """Alternating spans (>= 5 messages, so even the last persists from its first to its last
    message) starting autonomous, with one-message glitches placed at
    least 5 messages away from every span boundary (so the parts around a glitch persist); returns
    (stamps, modes, true switch indices)."""
    lengths = draw(st.lists(st.integers(5, 40), min_size=1, max_size=8))
    modes, switches = [], []
    for k, n in enumerate(lengths):
        if k:
            switches.append(len(modes))
        modes += [k % 2] * n
    modes = np.array(modes, np.int8)
    boundaries = np.array([0, *switches, len(modes)])
    inner = [i for i in range(len(modes)) if np.min(np.abs(boundaries - i)) >= 5]
    for i in draw(st.lists(st.sampled_from(inner), max_size=3, unique=True)) if inner else []:
        if modes[i - 1] == modes[i + 1] == modes[i]:
            modes[i] = 1 - modes[i]
    jitter = draw(st.lists(st.integers(-3_000_000, 3_000_000), min_size=len(modes), max_size=len(modes)))
    stamps = T0 + np.arange(len(modes)) * PERIOD_NS + np.array(jitter)
    return stamps, modes, switches


@settings(max_examples=60, deadline=None)
@given(control_logs(), st.randoms())
def test_debounce_recovers_spans_and_drops_glitches(log, rnd):
    stamps, modes, switches = log
    order = list(range(len(stamps)))
    rnd.shuffle(order)  # input order must not matter
    got = detect_interventions(stamps[order], modes[order], min_switch_s=0.3)
    # Manual spans are every second span: switches at odd positions start them, even ones end them.
    starts, ends = switches[0::2], switches[1::2]
    assert len(got) == len(starts)
    for iv, s in zip(got, starts):
        assert iv.start_ns == (stamps[s - 1] + stamps[s]) // 2 and not iv.open_start
        assert abs(iv.start_ns - stamps[s]) <= iv.start_err_ns <= PERIOD_NS
    for iv, e in zip(got, ends + [None]):
        assert iv.open_end == (e is None)
        assert iv.end_ns == (stamps[-1] if e is None else (stamps[e - 1] + stamps[e]) // 2)


def test_debounce_edges():
    t = T0 + np.arange(20) * PERIOD_NS
    assert detect_interventions(t[:0], np.zeros(0, np.int8), 0.3) == []
    manual = np.ones(20, np.int8)
    (iv,) = detect_interventions(t, manual, 0.3)
    assert iv.open_start and iv.open_end and iv.start_ns == t[0] and iv.end_ns == t[-1]
    # A single-message blip of autonomy inside an intervention does not split it.
    manual[5] = 0
    manual[12:] = 0
    (iv,) = detect_interventions(t, manual, 0.3)
    assert iv.open_start and iv.end_ns == (t[11] + t[12]) // 2
    # Other mode values (unknown) are not manual.
    assert detect_interventions(t, np.full(20, -1, np.int8), 0.3) == []
    # No debouncing: the blip is its own switch.
    assert len(detect_interventions(t, manual, 0.0)) == 2


@st.composite
def streams(draw):
    """Plans every 200 ms arriving up to 150 ms late (any order), control at 10 Hz in order."""
    n_ctrl = draw(st.integers(5, 80))
    ctrl_t = T0 + np.arange(n_ctrl) * PERIOD_NS + 1_000_000
    manual = np.array(draw(st.lists(st.booleans(), min_size=n_ctrl, max_size=n_ctrl)))
    plan_t = T0 + np.arange(n_ctrl // 2) * 2 * PERIOD_NS
    delay = np.array(draw(st.lists(st.integers(0, 150_000_000), min_size=len(plan_t), max_size=len(plan_t))))
    return ctrl_t, manual, plan_t, plan_t + delay


@settings(max_examples=60, deadline=None)
@given(streams(), st.integers(50_000_000, 700_000_000))
def test_plan_keeper_keeps_exactly_the_usable_plans(s, lookback_ns):
    ctrl_t, manual, plan_t, plan_recv = s
    events = sorted(
        [(int(r), 1, i) for i, r in enumerate(plan_recv)] + [(int(t) + 2_000_000, 0, i) for i, t in enumerate(ctrl_t)]
    )
    keeper = PlanKeeper(lookback_ns)
    for _, kind, i in events:
        if kind == 0:
            keeper.on_control(int(ctrl_t[i]), bool(manual[i]))
        else:
            z = np.zeros(1)
            keeper.on_plan(Plan(int(plan_t[i]), "odom", np.zeros(1, np.int64), z, z, z))
    want = {
        int(p) for p in plan_t for k in np.flatnonzero(manual) if ctrl_t[max(k - 1, 0)] - lookback_ns <= p <= ctrl_t[k]
    }
    assert set(keeper.kept) == want


def _arc(t_s: np.ndarray, v: float = 1.2, w: float = 0.6, yaw0: float = 0.0):
    """Exact poses on a circular arc (odom frame), yaw unwrapped."""
    yaw = yaw0 + w * t_s
    return (v / w) * (np.sin(yaw) - np.sin(yaw0)), -(v / w) * (np.cos(yaw) - np.cos(yaw0)), yaw


def test_plan_trajectory_resamples_in_the_robot_frame_with_continuous_heading():
    t_ns = T0 + np.arange(51) * 100_000_000
    yaw0 = 3.0  # the arc crosses ±π: the stored (wrapped) yaw jumps
    x, y, yaw = _arc((t_ns - T0) * 1e-9, yaw0=yaw0)
    wrapped = (yaw + np.pi) % (2 * np.pi) - np.pi
    at_ns = T0 + 300_000_000
    xr, yr, yr_yaw = (v[0] for v in _arc(np.array([0.3]), yaw0=yaw0))
    assert plan_covers(t_ns, at_ns) and not plan_covers(t_ns, T0 + 1_100_000_000)
    # The robot's own heading at t carries whole extra turns (unwrapped odometry).
    got = plan_trajectory(t_ns, x, y, wrapped, at_ns, xr, yr, yr_yaw + 4 * np.pi)
    q = 0.3 + 0.2 * np.arange(1, 21)
    ex, ey, eyaw = _arc(q, yaw0=yaw0)
    c, s = np.cos(yr_yaw), np.sin(yr_yaw)
    want = np.stack([c * (ex - xr) + s * (ey - yr), -s * (ex - xr) + c * (ey - yr), eyaw - yr_yaw], 1)
    assert np.abs(got[:, :2] - want[:, :2]).max() < 0.01  # chord error of 0.1 s pose spacing
    assert np.allclose(got[:, 2], want[:, 2], atol=1e-9)
    assert np.all(np.diff(got[:, 2]) > 0)


def test_executed_trajectory_and_ade():
    t_s = np.arange(100) * 0.05
    x, y, yaw = _arc(t_s)
    traj = executed_trajectory(x, y, yaw, 10)
    assert traj.shape == (20, 3)
    assert np.allclose(traj[:, 2], 0.6 * 0.2 * np.arange(1, 21))
    assert np.allclose(np.hypot(traj[:, 0], traj[:, 1]), 2 * (1.2 / 0.6) * np.sin(0.6 * 0.2 * np.arange(1, 21) / 2))
    shifted = traj + np.array([0.3, 0.4, 1.0])
    assert ade_m(traj, shifted) == pytest.approx(0.5)
    far_tail = shifted.copy()
    far_tail[5:] += 100.0
    assert ade_m(traj, far_tail, np.arange(20) < 5) == pytest.approx(0.5)  # only the masked-in waypoints


def test_human_waypoints_end_at_the_hand_back():
    # Hand-back 1.0 s after t: waypoints at 0.2 .. 1.0 s are the human's (the pose at the instant too).
    valid = human_waypoints(T0, T0 + 1_000_000_000)
    assert valid.tolist() == [k < 5 for k in range(20)]
    assert human_waypoints(T0, T0 + 999_999_999).sum() == 4 and human_waypoints(T0, T0 + 10**10).all()
    traj = np.ones((20, 3))
    masked = mask_trajectory(traj, valid)
    assert np.array_equal(masked[:5], traj[:5]) and not masked[5:].any()
    with pytest.raises(ValueError, match="preference config"):
        PreferenceConfig(min_human_s=0.1)  # under one waypoint period: x+ could be empty


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(1, 9), st.booleans(), st.integers(0, 2**31))
def test_nearest_anchor_with_a_mask_ignores_the_masked_waypoints(n, k, use_yaw, seed):
    rng = np.random.default_rng(seed)
    traj = rng.normal(0, 3, (n, 20, 3))
    anchors = rng.uniform(-1, 1, (k, 20, 3))
    valid = np.arange(20)[None] < rng.integers(1, 21, (n, 1))
    noisy = np.where(valid[..., None], traj, rng.normal(0, 30, traj.shape))  # garbage where masked out
    got = nearest_anchor(normalize_traj(noisy, 4.0), anchors, use_yaw, valid)
    x = normalize_traj(traj, 4.0)
    dims = 3 if use_yaw else 2
    d = (((x[:, None, :, :dims] - anchors[None, :, :, :dims]) ** 2) * valid[:, None, :, None]).sum(axis=(2, 3))
    best = d.min(axis=1)
    assert np.all(d[np.arange(n), got] <= best + 1e-9 * (1 + best))
    assert np.array_equal(
        nearest_anchor(x, anchors, use_yaw, np.ones((n, 20), bool)), nearest_anchor(x, anchors, use_yaw)
    )


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(1, 9), st.booleans(), st.integers(0, 2**31))
def test_nearest_anchor_matches_brute_force(n, k, use_yaw, seed):
    rng = np.random.default_rng(seed)
    traj = rng.normal(0, 3, (n, 20, 3))
    anchors = rng.uniform(-1, 1, (k, 20, 3))
    x = normalize_traj(traj, 4.0)
    got = nearest_anchor(x, anchors, use_yaw)
    dims = 3 if use_yaw else 2
    d = ((x[:, None, :, :dims] - anchors[None, :, :, :dims]) ** 2).sum(axis=(2, 3))
    best = d.min(axis=1, keepdims=True)
    assert np.all(d[np.arange(n), got] <= best[:, 0] + 1e-9 * (1 + best[:, 0]))


def test_nearest_anchor_rejects_bad_inputs():
    with pytest.raises(ValueError, match="anchors"):
        nearest_anchor(np.zeros((1, 20, 3)), np.zeros((4, 10, 3)))
    with pytest.raises(ValueError, match="anchors"):
        nearest_anchor(np.zeros((1, 20, 3)), np.zeros((0, 20, 3)))


def test_normalize_traj_clips_xy_only():
    got = normalize_traj(np.array([[[10.0, -10.0, np.pi]] * 20]), 5.0)
    assert np.allclose(got[0, 0], [1.0, -1.0, 1.0])


def test_the_interventions_table_needs_a_source():
    rows = [
        {
            "source": "a",
            "dataset_id": 0,
            "embodiment_id": 0,
            "robot_instance": r,
            "log_index": i,
            "episode_id": None,
            "intervention_index": None,
            "start_ns": 0,
            "end_ns": int(d * 1e9),
            "duration_s": d,
            "start_err_ns": 0,
            "end_err_ns": 0,
            "open_start": o,
            "open_end": False,
            "plan_stamp_ns": None,
            "n_pairs": 0,
        }
        for i, (r, d, o) in enumerate([("r1", 2.0, False), ("r2", 4.0, False), ("r1", 9.0, True)])
    ]
    assert conform(pa.Table.from_pylist(rows, schema=INTERVENTIONS), "interventions").num_rows == 3
    with pytest.raises(ValueError, match="source"):
        conform(pa.Table.from_pylist([rows[0] | {"source": None}], schema=INTERVENTIONS), "interventions")
