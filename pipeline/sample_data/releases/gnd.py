"""Sample GND log: a ROS1 bag of a Jackal with the topics the GND devkit needs (jingGM/GND readme.md,
"Necessary ROS Topics").

- ``/camera/color/image_raw/compressed``: ``sensor_msgs/CompressedImage`` JPEG of the RealSense
  colour camera, 640x480 (scaled here by ``width / 1920``) at 30 Hz (realsense2_camera's defaults;
  the devkit does not state them), frame ``camera_color_optical_frame``; its ``sensor_msgs/CameraInfo``
  on ``/camera/camera_info`` per image (the colour stream's near-zero distortion: plumb_bob, D = 0),
  also written as a camera_info YAML per robot, ``gnd/camera_info/<instance>.yaml``;
- ``/odometry/filtered``: ``nav_msgs/Odometry`` of robot_localization's EKF (odom -> base_link),
  50 Hz (the Jackal's ekf frequency), exact true poses;
- ``/gps/fix``: ``sensor_msgs/NavSatFix`` at 5 Hz, 0.3 m noise per axis and a 2 s outage
  (status -1), what the devkit's ``module_navsat.launch`` feeds navsat_transform (``gps/fix``).

Lidar (``/velodyne_points`` or ``/ouster/points``), IMU, the 360 camera and tf are not written:
nothing here reads them. Recorded at George Mason University (the GPS origin).
"""

from __future__ import annotations

from pathlib import Path

from fleetdata.pipeline.sample_data.jobs import LogJob, SampleDataConfig, log_seconds, rectified_pinhole_calibration
from fleetdata.pipeline.sample_data.logs import LogSpec, LogTruth, SensorSpec
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.writers import Ros1Extras, Topics, camera_info_yaml, write_ros1_bag
from fleetdata.storage.atomic import write_bytes_atomic

FOLDER = "gnd"
DATASET = "gnd"
ROBOT = "gnd-jackal-01"
BAG = "gnd/gmu_000.bag"
NAME = "gnd_gmu_000"
IMAGE_TOPIC = "/camera/color/image_raw/compressed"
INFO_TOPIC = "/camera/camera_info"
ODOM_TOPIC = "/odometry/filtered"
GPS_TOPIC = "/gps/fix"
CAMERA_HZ, ODOM_HZ, GPS_HZ = 30.0, 50.0, 5.0
T0_NS = 1_700_000_000_000_000_000  # November 2023
REALSENSE_640_FX_PX = 615.0  # D435 colour at 640x480: ~55 deg horizontal field of view


def calibration_path(robot_instance: str) -> str:
    return f"{FOLDER}/camera_info/{robot_instance}.yaml"


def _camera(cfg: SampleDataConfig) -> dict:
    """The Jackal's RealSense colour camera (distortion-free) and the registry's mount."""
    return rectified_pinhole_calibration(cfg, DATASET, ROBOT, (640, 480), REALSENSE_640_FX_PX, (64, 48))


def plan_jobs(cfg: SampleDataConfig) -> list[LogJob]:
    spec = LogSpec(
        name=NAME,
        dataset=DATASET,
        embodiment="jackal",
        robot_instance=ROBOT,
        duration_s=log_seconds(cfg),
        t0_ns=T0_NS,
        camera=SensorSpec(
            IMAGE_TOPIC, CAMERA_HZ, stamp_jitter_ms=0.5, latency_ms=30, latency_jitter_ms=8, drop_prob=0.002
        ),
        odom=SensorSpec(ODOM_TOPIC, ODOM_HZ, stamp_jitter_ms=0.3, latency_ms=3),
        gps=SensorSpec(GPS_TOPIC, GPS_HZ, stamp_jitter_ms=2.0, latency_ms=20),
        seed=(cfg.seed, 6, 0),
        origin_lat_deg=38.8316,  # George Mason University, Fairfax
        origin_lon_deg=-77.3080,
    )
    topics = Topics(IMAGE_TOPIC, ODOM_TOPIC, gps=GPS_TOPIC)
    return [LogJob(spec, DATASET, BAG, topics, _camera(cfg), files=(calibration_path(ROBOT),))]


def write_log(out: Path, job: LogJob, truth: LogTruth, renderer: Renderer, jpeg_quality: int, on_frame) -> dict:
    extras = Ros1Extras(
        gps_topic=GPS_TOPIC,
        camera_info_topic=INFO_TOPIC,
        image_frame_id="camera_color_optical_frame",
        image_format="rgb8; jpeg compressed bgr8",
    )
    counts = write_ros1_bag(out / job.path, truth, renderer, job.topics, jpeg_quality, on_frame, extras)
    write_bytes_atomic(camera_info_yaml(renderer.camera, "camera_color").encode(), out / calibration_path(ROBOT))
    return counts
