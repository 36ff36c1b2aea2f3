"""Sample MuSoHu log: a ROS1 bag as the helmet's ``record.py`` records it (RobotiXX/MuSoHu-data-collection).

Layout (one bag per trial, ``<mmddyyyy>_<initials>_<scene>_<n>_<context>.bag``, as record.py names
them), the topics the devkit's parser reads (``scripts/conf/parser.yaml``, ``musohu_parser.py``):

- ``/zed2/zed_node/rgb/image_rect_color/compressed``: ``sensor_msgs/CompressedImage`` JPEG of the
  ZED2's rectified left image, HD720 (1280x720, scaled here by ``width / 1920``) at 30 Hz
  (``zed2.yaml``: resolution 2, pub_frame_rate 30), frame ``zed2_left_camera_optical_frame``;
- ``/zed2/zed_node/rgb/camera_info``: its ``sensor_msgs/CameraInfo`` per image (rectified: plumb_bob
  with D = 0), also written as a camera_info YAML per helmet, ``musohu/camera_info/<instance>.yaml``
  (what a build spec's ``calibration:`` points at; camera_info has no mount, the registry's
  ``camera.mount`` gives it);
- ``/zed2/zed_node/odom``: ``nav_msgs/Odometry`` of the helmet (odom -> base_link, ZED VIO) at
  30 Hz. Its position is the walker's (the truth's); its orientation is the HEAD's: body heading
  plus head turns (:class:`HeadTurns`, +-30-55 deg looking around, a few seconds per glance), and
  the images are rendered from the head's pose, as a helmet camera sees. The twist is the rig's.

No GPS (the suite has none). Lidar, depth, IMU and /action are not written: nothing here reads them.
The camera sits on the head's vertical turning axis (mount x = y = 0), so head turns do not move it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleetdata.pipeline.sample_data.jobs import LogJob, SampleDataConfig, log_seconds, rectified_pinhole_calibration
from fleetdata.pipeline.sample_data.logs import LogSpec, LogTruth, SensorSpec
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.writers import Ros1Extras, Topics, camera_info_yaml, write_ros1_bag
from fleetdata.storage.atomic import write_bytes_atomic

FOLDER = "musohu"
DATASET = "musohu"
ROBOT = "musohu-helmet-01"
BAG = "musohu/01032023_ab_library_1_casual.bag"
NAME = "musohu_01032023_ab_library_1_casual"
IMAGE_TOPIC = "/zed2/zed_node/rgb/image_rect_color/compressed"
INFO_TOPIC = "/zed2/zed_node/rgb/camera_info"
ODOM_TOPIC = "/zed2/zed_node/odom"
RATE_HZ = 30.0
T0_NS = 1_672_706_562_000_000_000  # 2023-01-03, when the repo's frames.gv was recorded
ZED2_HD720_FX_PX = 528.0  # ZED2 rectified HD720: ~101 deg horizontal field of view


def calibration_path(robot_instance: str) -> str:
    return f"{FOLDER}/camera_info/{robot_instance}.yaml"


@dataclass(frozen=True)
class HeadTurns:
    """Head yaw relative to the body (rad) at stamps: a slow glance left/right of ``amp_rad`` every
    ``period_s`` plus a quicker small scan, both sinusoids from the log's start."""

    t0_ns: int
    amp_rad: float
    period_s: float
    phase_rad: float
    scan_amp_rad: float
    scan_period_s: float

    @classmethod
    def of(cls, spec: LogSpec) -> HeadTurns:
        rng = np.random.default_rng([*spec.seed, 11])
        return cls(
            spec.t0_ns,
            math.radians(rng.uniform(35.0, 45.0)),
            rng.uniform(3.0, 5.0),
            rng.uniform(-math.pi, math.pi),
            math.radians(rng.uniform(8.0, 12.0)),
            rng.uniform(1.2, 1.8),
        )

    def __call__(self, t_ns: np.ndarray) -> np.ndarray:
        t_s = (np.asarray(t_ns, dtype=np.int64) - self.t0_ns) * 1e-9
        return self.amp_rad * np.sin(2 * np.pi * t_s / self.period_s + self.phase_rad) + self.scan_amp_rad * np.sin(
            2 * np.pi * t_s / self.scan_period_s
        )


def _camera(cfg: SampleDataConfig) -> dict:
    """The helmet's ZED2 (rectified: distortion-free) and the registry's helmet mount."""
    return rectified_pinhole_calibration(cfg, DATASET, ROBOT, (1280, 720), ZED2_HD720_FX_PX, (64, 36))


def plan_jobs(cfg: SampleDataConfig) -> list[LogJob]:
    spec = LogSpec(
        name=NAME,
        dataset=DATASET,
        embodiment="human_walking",
        robot_instance=ROBOT,
        duration_s=log_seconds(cfg),
        t0_ns=T0_NS,
        camera=SensorSpec(
            IMAGE_TOPIC, RATE_HZ, stamp_jitter_ms=0.5, latency_ms=35, latency_jitter_ms=8, drop_prob=0.002
        ),
        odom=SensorSpec(ODOM_TOPIC, RATE_HZ, stamp_jitter_ms=0.5, latency_ms=8),
        seed=(cfg.seed, 5, 0),
        origin_lat_deg=38.8316,  # George Mason University, Fairfax
        origin_lon_deg=-77.3080,
    )
    topics = Topics(IMAGE_TOPIC, ODOM_TOPIC)
    return [LogJob(spec, DATASET, BAG, topics, _camera(cfg), files=(calibration_path(ROBOT),))]


def write_log(out: Path, job: LogJob, truth: LogTruth, renderer: Renderer, jpeg_quality: int, on_frame) -> dict:
    extras = Ros1Extras(
        camera_info_topic=INFO_TOPIC,
        sensor_yaw_rad=HeadTurns.of(job.spec),
        image_frame_id="zed2_left_camera_optical_frame",
        image_format="bgra8; jpeg compressed bgr8",
    )
    counts = write_ros1_bag(out / job.path, truth, renderer, job.topics, jpeg_quality, on_frame, extras)
    text = camera_info_yaml(renderer.camera, "zed2_left")
    write_bytes_atomic(text.encode(), out / calibration_path(job.spec.robot_instance))
    return counts
