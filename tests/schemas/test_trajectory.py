"""Ground-truth motion: exact integration and plans that match the executed future."""

import numpy as np

from fleetdata.pipeline.sample_data.logs import LogSpec, SensorSpec, synthesize_log
from fleetdata.pipeline.sample_data.trajectory import Commands, integrate

T0 = 1_700_000_000_000_000_000


def test_constant_arc_is_exact_and_at_interpolates_on_the_arc():
    n, dt_ns = 401, 5_000_000
    cmd = Commands(T0, dt_ns, np.full(n, 1.0), np.full(n, 0.5))
    poses = integrate(cmd)
    t_s = (n - 1) * dt_ns * 1e-9
    radius = 1.0 / 0.5
    assert np.isclose(poses.x_m[-1], radius * np.sin(0.5 * t_s), atol=1e-12)
    assert np.isclose(poses.y_m[-1], radius * (1 - np.cos(0.5 * t_s)), atol=1e-12)
    x, y, yaw = poses.at(T0 + 1_234_567_891)
    tau = 1.234567891
    assert np.allclose(
        [x, y, yaw], [radius * np.sin(0.5 * tau), radius * (1 - np.cos(0.5 * tau)), 0.5 * tau], atol=1e-12
    )


def _fleet_spec(seed=(0, 1)) -> LogSpec:
    return LogSpec(
        "f",
        "fleet",
        "fleet_delivery",
        "fleet-017",
        30.0,
        T0,
        SensorSpec("/cam", 20, latency_ms=40, latency_jitter_ms=10),
        SensorSpec("/odom", 100),
        seed,
        gps=SensorSpec("/gps/fix", 5),
        with_interventions=True,
    )


def test_synthetic_log_is_deterministic_and_sane():
    a, b = synthesize_log(_fleet_spec()), synthesize_log(_fleet_spec())
    assert np.array_equal(a.poses.x_m, b.poses.x_m) and np.array_equal(a.camera.stamp_ns, b.camera.stamp_ns)
    assert a.interventions and a.plans
    # Header stamps near-periodic, receive times later than stamps and monotonic per topic.
    period = np.diff(a.camera.stamp_ns)
    assert np.all(period > 0) and abs(np.median(period) - 50_000_000) < 1_000_000
    assert np.any(a.camera.stamp_ns % 256 != 0)  # full ns resolution, not float-rounded
    assert np.all(a.camera.recv_ns > a.camera.stamp_ns) and np.all(np.diff(a.camera.recv_ns) >= 0)
    speeds = np.abs(a.poses.v_mps)
    assert speeds.max() <= 1.8 + 1e-9 and (a.poses.v_mps < 0).any() | (speeds < 0.05).any()


def test_plans_equal_the_executed_future_when_no_human_takes_over():
    truth = synthesize_log(_fleet_spec())
    checked = 0
    for plan in truth.plans:
        if plan.t_ns[-1] > truth.poses.t_end_ns:
            continue
        overlaps = any(iv.start_ns < plan.t_ns[-1] and iv.end_ns > plan.stamp_ns for iv in truth.interventions)
        x, y, yaw = truth.poses.at(plan.t_ns)
        err = np.abs(x - plan.x_m).max()
        if overlaps:
            continue
        assert err < 1e-9 and np.abs(yaw - plan.yaw_rad).max() < 1e-9
        checked += 1
    assert checked > 20
    # At a takeover the plan and the human's path differ: that difference is the preference signal.
    iv = truth.interventions[0]
    last = max((p for p in truth.plans if p.stamp_ns <= iv.start_ns), key=lambda p: p.stamp_ns)
    x, y, _ = truth.poses.at(last.t_ns[last.t_ns <= truth.poses.t_end_ns])
    assert np.hypot(x - last.x_m[: len(x)], y - last.y_m[: len(y)]).max() > 0.3
