"""Synthetic ``frames/`` and ``samples/`` tables that conform to the schemas, for the shard and
loader tests, the loader benchmark and the training example (no dependence on upstream stages).

Frames: a camera panning over a textured strip (multi-scale noise, edges), so consecutive
frames are similar like real video (fair to H.264) and JPEGs have a realistic size (~15 KB at
352x128, quality 90). Labels: random but valid (float32 trajectories, ``traj_norm`` = xy /
scale_m clipped to [-1, 1] and dθ / π, flags, anchors in 0..63 or null, context_distinct_frames
in 1..11). Sample ticks follow the labels stage at the episode's ``context_stride`` s: t in
[10·s, n_ticks - 82]. ``missing_ticks`` drops frames (as a failed decode would).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from fleetdata.schemas.tables import (
    CONTEXT_FRAMES,
    CONTEXT_TICKS,
    HORIZON_TICKS,
    HORIZON_WAYPOINTS,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    TICK_NS,
)
from fleetdata.schemas.validate import conform
from fleetdata.storage.atomic import write_parquet_atomic

PAN_PX = 3  # camera pan per tick


@dataclass(frozen=True)
class SyntheticEpisode:
    episode_id: str
    n_ticks: int
    dataset_id: int = 0
    embodiment_id: int = 0
    split: str = "train"
    scale_m: float = 2.5
    missing_ticks: tuple[int, ...] = ()
    context_stride: int = 1


def episode_id(seed: int, index: int) -> str:
    return hashlib.sha256(f"synthetic:{seed}:{index}".encode()).hexdigest()[:16]


def _texture(rng: np.random.Generator, width: int) -> np.ndarray:
    """An RGB strip IMAGE_HEIGHT x width with detail at several scales."""
    h = IMAGE_HEIGHT
    img = np.zeros((h, width, 3), np.float32)
    for sigma, amp in ((24, 90), (6, 45), (1.5, 28), (0.6, 14)):
        img += amp * cv2.GaussianBlur(rng.standard_normal((h, width, 3)).astype(np.float32), (0, 0), sigma)
    for _ in range(width // 40):  # posts and tile joints: sharp edges
        x, w = int(rng.integers(0, width)), int(rng.integers(2, 12))
        img[:, x : x + w] += rng.uniform(-60, 60, 3)
    img[h // 2 :] += np.linspace(0, 40, h - h // 2)[:, None, None]
    return np.clip(img + 120, 0, 255).astype(np.uint8)


def frames_table(ep: SyntheticEpisode, rng: np.random.Generator, quality: int = 90) -> pa.Table:
    strip = _texture(rng, IMAGE_WIDTH + PAN_PX * ep.n_ticks)
    ticks = [t for t in range(ep.n_ticks) if t not in set(ep.missing_ticks)]
    jpegs = []
    for t in ticks:
        view = strip[:, PAN_PX * t : PAN_PX * t + IMAGE_WIDTH]
        noisy = np.clip(view.astype(np.int16) + rng.integers(-3, 4, view.shape), 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(noisy, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for tick {t}")
        jpegs.append(buf.tobytes())
    n = len(ticks)
    return conform(
        pa.table(
            {
                "episode_id": [ep.episode_id] * n,
                "tick": pa.array(ticks, pa.int32()),
                "t_ns": pa.array([t * TICK_NS for t in ticks], pa.int64()),
                "frame_offset_ns": pa.array([0] * n, pa.int64()),
                "jpeg": pa.array(jpegs, pa.binary()),
                "width": pa.array([IMAGE_WIDTH] * n, pa.int16()),
                "height": pa.array([IMAGE_HEIGHT] * n, pa.int16()),
                "view_id": ["synthetic"] * n,
            }
        ),
        "frames",
    )


def _vectors(a: np.ndarray) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(a.astype(np.float32).reshape(-1)), int(np.prod(a.shape[1:])))


def samples_table(ep: SyntheticEpisode, rng: np.random.Generator) -> pa.Table:
    ticks = np.arange(CONTEXT_TICKS * ep.context_stride, ep.n_ticks - HORIZON_TICKS - 1)
    n = len(ticks)
    traj = np.cumsum(rng.normal([0.15, 0.0, 0.0], [0.08, 0.05, 0.04], (n, HORIZON_WAYPOINTS, 3)), axis=1)
    traj = traj.astype(np.float32)
    norm = np.concatenate(
        [np.clip(traj[..., :2] / np.float32(ep.scale_m), -1, 1), traj[..., 2:] / np.float32(np.pi)], axis=-1
    ).astype(np.float32)
    anchors = rng.integers(0, 64, n)
    flags = rng.random((5, n)) < [[0.1], [0.05], [0.05], [0.02], [0.3]]
    table = pa.table(
        {
            "episode_id": [ep.episode_id] * n,
            "tick": pa.array(ticks, pa.int32()),
            "t_ns": pa.array(ticks * TICK_NS, pa.int64()),
            "dataset_id": pa.array([ep.dataset_id] * n, pa.int16()),
            "embodiment_id": pa.array([ep.embodiment_id] * n, pa.int16()),
            "robot_instance": [f"robot-{ep.dataset_id}"] * n,
            "split": [ep.split] * n,
            "traj_m": _vectors(traj),
            "traj_norm": _vectors(norm),
            "vo": _vectors(rng.normal(0, 0.05, (n, CONTEXT_TICKS, 3))),
            "context_stride": pa.array([ep.context_stride] * n, pa.int16()),
            "goal_xy_m": _vectors(rng.normal(0, 5, (n, 1, 2))),
            "goal_source": np.where(flags[4], "gps", "odometry").tolist(),
            "scale_m": pa.array([ep.scale_m] * n, pa.float32()),
            "stationary": flags[0],
            "reversing": flags[1],
            "near_intervention": flags[2],
            "clipped": np.any(np.abs(traj[..., :2]) > ep.scale_m, axis=(1, 2)),
            "anchor_id": pa.array(anchors, pa.int16(), mask=flags[3]),
        }
    )
    # Drawn after every other label, so those stay what they were before this column existed.
    distinct = pa.array(rng.integers(1, CONTEXT_FRAMES + 1, n), pa.int16())
    fit_rms = pa.array(rng.uniform(0.2, 1.5, n), pa.float32(), mask=~flags[4])  # GPS goals only
    table = table.append_column("context_distinct_frames", distinct).append_column("goal_fit_rms_m", fit_rms)
    table = table.append_column("camera_rate_hz", pa.array([20.0 / ep.context_stride] * n, pa.float32()))
    table = table.append_column("odom_rate_hz", pa.array([50.0] * n, pa.float32()))
    return conform(table, "samples")


def write_synthetic(root: str | Path, episodes: Sequence[SyntheticEpisode], seed: int = 0) -> Path:
    """``root/frames/<episode_id>.parquet`` and ``root/samples/<episode_id>.parquet``; returns root."""
    root = Path(root)
    for i, ep in enumerate(episodes):
        rng = np.random.default_rng([seed, i])
        write_parquet_atomic(frames_table(ep, rng), root / "frames" / f"{ep.episode_id}.parquet")
        write_parquet_atomic(samples_table(ep, rng), root / "samples" / f"{ep.episode_id}.parquet")
    return root


def synthetic_episodes(
    n: int, n_ticks: int, seed: int = 0, groups: Sequence[tuple[int, int]] = ((0, 0), (1, 1)), split: str = "train"
) -> list[SyntheticEpisode]:
    """``n`` episodes cycling over (dataset_id, embodiment_id) ``groups``."""
    return [SyntheticEpisode(episode_id(seed, i), n_ticks, *groups[i % len(groups)], split=split) for i in range(n)]
