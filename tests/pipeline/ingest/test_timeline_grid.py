"""The tick grid against known camera clocks: phase-aligned for 20 Hz and faster, nearest frame below."""

from __future__ import annotations

import numpy as np
import pytest

from fleetdata.pipeline.ingest.raw import FrameStream, PoseStream, RawLog
from fleetdata.pipeline.ingest.timeline import build_timelines

T0 = 1_700_000_000_000_000_000
NS = 1_000_000_000


def _log(camera_hz: float, phase_ns: int, jitter_ms: float, seconds: float = 30.0, seed: int = 0) -> RawLog:
    rng = np.random.default_rng(seed)
    n = int(seconds * camera_hz)
    frames = (
        T0 + phase_ns + np.round(np.arange(n) * NS / camera_hz + rng.normal(0, jitter_ms * 1e6, n)).astype(np.int64)
    )
    odom_t = T0 + np.arange(int(seconds * 100) + 50) * 10_000_000
    k = len(odom_t)
    odom = PoseStream(odom_t, np.linspace(0, 30, k), np.zeros(k), np.zeros(k), np.ones(k), np.zeros(k))
    return RawLog("grid.bag", "scand_jackal", "r", "0" * 64, "header", odom, FrameStream(frames, np.arange(n), "/img"))


@pytest.mark.parametrize("phase_ms", [0.0, 13.0, 37.5, 49.0])
def test_a_20hz_camera_puts_every_tick_on_a_frame_whatever_its_phase(phase_ms):
    res = build_timelines(_log(20.0, int(phase_ms * 1e6), jitter_ms=0.0), 2.0, 2.0)
    (ep,) = res.episodes
    assert np.all(np.diff(ep.t_ns) == 50_000_000)
    assert np.all(ep.valid) and np.all(ep.frame_offset_ns == 0)


def test_jittered_20hz_and_30hz_cameras_sit_within_their_jitter_of_the_ticks():
    (ep,) = build_timelines(_log(20.0, 21_000_000, jitter_ms=1.0), 2.0, 2.0).episodes
    assert np.median(np.abs(ep.frame_offset_ns)) / 1e6 < 1.0
    # 30 Hz: frames at 0, 33.3, 66.7 ms; every other tick lies between two frames (16.7 ms off at best).
    (ep,) = build_timelines(_log(30.0, 5_000_000, jitter_ms=0.0), 2.0, 2.0).episodes
    assert np.median(np.abs(ep.frame_offset_ns)) / 1e6 < 8.4


def test_a_slow_camera_keeps_the_nearest_frame_rule():
    res = build_timelines(_log(15.0, 7_000_000, jitter_ms=0.5), 2.0, 2.0)
    (ep,) = res.episodes
    assert ep.t_ns[0] == max(T0, T0 + 7_000_000 - res.frame_tolerance_ns)  # the grid starts with the span
    assert np.abs(ep.frame_offset_ns).max() <= res.frame_tolerance_ns
