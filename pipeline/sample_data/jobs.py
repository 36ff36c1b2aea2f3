"""What the sample-data generator is asked for and what it plans: one :class:`LogJob` per log.

A job is synthesised (:func:`fleetdata.pipeline.sample_data.logs.synthesize_log`), rendered with its
camera and mount, and written in its format (``fmt``): a ROS container, the GNM folder, or one of
the release layouts of :mod:`fleetdata.pipeline.sample_data.releases`. Paths are relative to OUT.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleetdata.pipeline.sample_data.logs import LogSpec
from fleetdata.pipeline.sample_data.writers import Topics
from fleetdata.pipeline.video.camera import CameraMount, PinholeRadtan
from fleetdata.schemas.registry import packaged_registry


@dataclass(frozen=True)
class SampleDataConfig:
    out: Path
    seed: int = 0
    minutes: float = 1.0
    width: int = 1920
    height: int = 1080
    workers: int = 0  # 0: one per CPU core
    jpeg_quality: int = 90
    datasets: tuple[str, ...] | None = None  # only these datasets' logs (None: all)
    h264_bframes: int = 0  # fleet video B-frames (pyramid, open GOP) like a phone camera; 0: a robot's encoder
    force: bool = False  # write into a non-empty folder this generator did not make


@dataclass(frozen=True)
class LogJob:
    """One log to make. ``path``: what a build spec's glob matches (the log's identity);
    ``files``: every other file the job writes besides its calibration and truth sidecars (a release
    layout's videos, tables and metadata), so the generator can own and check them; ``calibration``:
    the true camera and mount (``calibration/<robot_instance>.json``)."""

    spec: LogSpec
    fmt: str  # "ros1_bag" | "ros2_mcap" | "gnm_folder" | a name in releases.SAMPLE_RELEASES
    path: str
    topics: Topics
    calibration: dict
    files: tuple[str, ...] = ()


def instance_rng(seed: int, robot_instance: str) -> np.random.Generator:
    """Per-robot randomness that does not depend on which logs are generated."""
    digest = hashlib.sha256(f"{seed}:{robot_instance}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def rectified_pinhole_calibration(
    cfg: SampleDataConfig,
    dataset: str,
    robot_instance: str,
    native_size: tuple[int, int],
    native_fx_px: float,
    min_size: tuple[int, int],
) -> dict:
    """A ``LogJob.calibration`` for a distortion-free camera of ``native_size`` (w, h) px and focal
    ``native_fx_px`` at that size, scaled by ``cfg.width / 1920`` (at least ``min_size``), with the
    instance's small focal and principal-point variation, mounted where the dataset's packaged
    ``camera.mount`` says (a camera_info calibration carries no mount)."""
    scale = cfg.width / 1920
    w, h = max(min_size[0], round(native_size[0] * scale)), max(min_size[1], round(native_size[1] * scale))
    rng = instance_rng(cfg.seed, robot_instance)
    f = native_fx_px * scale * (1 + float(rng.normal(0.0, 0.005)))
    cx = (w - 1) / 2 + float(rng.normal(0, 0.004 * w))
    cy = (h - 1) / 2 + float(rng.normal(0, 0.004 * w))
    camera = PinholeRadtan(w, h, f, f, cx, cy)
    packaged = packaged_registry().datasets[dataset].camera
    assert packaged is not None and packaged.mount is not None  # the datasets this serves pin their mount
    mount = CameraMount.from_dict(packaged.mount)
    return {"robot_instance": robot_instance, "dataset": dataset, "camera": camera.to_dict(), "mount": mount.to_dict()}


def log_seconds(cfg: SampleDataConfig, minimum_s: float = 20.0) -> float:
    """How long one public dataset's sample log lasts for ``cfg.minutes`` (at least ``minimum_s``)."""
    return max(minimum_s, cfg.minutes * 60)
