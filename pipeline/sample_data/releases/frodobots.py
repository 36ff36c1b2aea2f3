"""A FrodoBots-2K ride in its release layout: CSV tables + the front camera as HLS (MPEG-TS).

``frodobots/output_rides_0/ride_<id>_<YYYYmmddHHMMSS>/`` (the converters glob ``*/ride_*``) holds:

- ``control_data_<id>.csv``: ``linear,angular,rpm_1,rpm_2,rpm_3,rpm_4,timestamp`` at ~10 Hz;
  timestamp in Unix seconds (ms digits) = the true time of the motion + 0.5 s (the latency the MBRA
  converter takes off). ``linear`` / ``angular`` are the commands that the converter's integration
  (``convert_control_to_odom``: v = 0.83 * linear, w = 0.9 * angular, heading updated first) turns
  into the true motion between rows: angular_i = (yaw_{i+1} - yaw_i) / (0.9 dt), so the derived
  yaw is exact at every row; linear_i = the true chord projected on the new heading / (0.83 dt),
  so the derived position differs from the truth only by that scheme's heading error (half a
  row's turn, |chord| * sin(dyaw / 2) per row, which accumulates on a turn). RPMs (integers) are
  the true wheel speeds, left = rpm_1 / rpm_3, right = rpm_2 / rpm_4, wheel radius 0.065 m,
  track 0.306 m (the converter's ``ROBOT_WHEEL_R`` / ``ROBOT_L``).
- ``front_camera_timestamps_<id>.csv``: ``frame_id,timestamp`` (Unix seconds, ms): one row per
  frame of the video, at the frame's true capture time (dropped frames are in neither).
- ``gps_data_<id>.csv``: ``latitude,longitude,timestamp`` (Unix ms, integer) at ~1 Hz, 1 m noise.
- ``imu_data_<id>.csv``: ``accelerometer,gyroscope,compass``: per second, JSON lists of
  ``[x, y, z, timestamp_s]`` (accelerometer in g at 10 Hz, gyroscope x = yaw rate in deg/s,
  compass in raw LSB whose heading atan2(y, z) + pi/2 is the true ENU heading, as the converters'
  ``convert_mag_to_yaw`` reads it); the reader does not use it.
- ``recordings/<sid>_frodobot_<robot>__uid_s_1000__uid_e_video.m3u8`` naming
  ``..._video_<UTC YYYYmmddHHMMSSmmm>.ts`` segments of 4 s (Agora cloud recording names): H.264
  (libx264, single-threaded, fixed options) with SPS/PPS in band, a fresh IDR per segment, PTS on
  one 90 kHz clock from the capture times, muxed with FFmpeg's ``mpegts`` muxer, bitexact.

The rear camera, audio and their timestamp tables are not written. The camera has no calibration
(``camera.calibration: none``): the frames are rendered through the same centred pinhole the
pipeline assumes (``assumed_hfov_deg``), at the dataset's packaged mount.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from datetime import UTC, datetime
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from fleetdata.pipeline.sample_data.jobs import LogJob, SampleDataConfig, log_seconds
from fleetdata.pipeline.sample_data.logs import LogSpec, LogTruth, SensorSpec
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.writers import Topics, h264_encoder
from fleetdata.pipeline.video.calibration import assumed_pinhole
from fleetdata.pipeline.video.camera import CameraMount

FOLDER = "frodobots"
RIDE_ID = "38222"
ROBOT = "6260be"
SESSION = "a14225119d427b9d7ec99abdd1db4932"
T0_NS = 1_714_527_410_000_000_000  # 2024-05-01 01:36:50 UTC
NATIVE_SIZE = (1024, 576)  # the EarthRover front camera's stream
ASSUMED_HFOV_DEG = 90.0  # as schemas/datasets.yaml: frodobots
MOUNT = CameraMount(0.10, 0.0, 0.25, 0.0, 0.0, 0.0)  # as schemas/datasets.yaml: frodobots camera.mount
SEGMENT_S = 4
MAX_V_MPS, MAX_W_RADPS = 0.83, 0.9
CONTROL_SHIFT_NS = 500_000_000
WHEEL_R_M, TRACK_M = 0.065, 0.306
TS_HZ = 90_000


def ride_folder(t0_ns: int = T0_NS) -> str:
    stamp = datetime.fromtimestamp(t0_ns / 1e9, UTC).strftime("%Y%m%d%H%M%S")
    return f"{FOLDER}/output_rides_0/ride_{RIDE_ID}_{stamp}"


def _utc_ms(t_ns: int) -> str:
    d = datetime.fromtimestamp(t_ns // 1_000_000_000, UTC)
    return d.strftime("%Y%m%d%H%M%S") + f"{(t_ns // 1_000_000) % 1000:03d}"


def playlist_name() -> str:
    return f"{SESSION}_frodobot_{ROBOT}__uid_s_1000__uid_e_video.m3u8"


def segment_names(duration_s: float, t0_ns: int = T0_NS) -> list[str]:
    stem = playlist_name()[: -len(".m3u8")]
    n = math.ceil(duration_s / SEGMENT_S)
    return [f"{stem}_{_utc_ms(t0_ns + k * SEGMENT_S * 1_000_000_000)}.ts" for k in range(n)]


def table_names() -> dict[str, str]:
    return {
        "control": f"control_data_{RIDE_ID}.csv",
        "camera": f"front_camera_timestamps_{RIDE_ID}.csv",
        "gps": f"gps_data_{RIDE_ID}.csv",
        "imu": f"imu_data_{RIDE_ID}.csv",
    }


def plan_jobs(cfg: SampleDataConfig) -> list[LogJob]:
    scale = cfg.width / 1920
    w = max(64, 2 * round(NATIVE_SIZE[0] * scale / 2))
    h = max(48, 2 * round(NATIVE_SIZE[1] * scale / 2))
    duration_s = log_seconds(cfg)
    folder = ride_folder()
    spec = LogSpec(
        name=Path(folder).name,
        dataset="frodobots",
        embodiment="earth_rover",
        robot_instance=f"frodobot-{ROBOT}",
        duration_s=duration_s,
        t0_ns=T0_NS,
        camera=SensorSpec("front_camera", 20.0, stamp_jitter_ms=1.0, latency_ms=0.0, drop_prob=0.003),
        odom=SensorSpec("control", 10.0, stamp_jitter_ms=2.0, latency_ms=0.0),
        gps=SensorSpec("gps", 1.0, stamp_jitter_ms=5.0, latency_ms=0.0),
        seed=(cfg.seed, 9, 0),
        origin_lat_deg=1.2966,  # Singapore, one of the Earth Rovers School cities
        origin_lon_deg=103.7764,
        gps_sigma_m=1.0,
    )
    calibration = {
        "robot_instance": spec.robot_instance,
        "dataset": "frodobots",
        "camera": assumed_pinhole(w, h, ASSUMED_HFOV_DEG).camera.to_dict(),
        "mount": MOUNT.to_dict(),
    }
    files = [f"{folder}/{name}" for name in table_names().values()]
    files += [f"{folder}/recordings/{name}" for name in (playlist_name(), *segment_names(duration_s))]
    topics = Topics("front_camera", "odometry", "gps")
    return [LogJob(spec, "frodobots", folder, topics, calibration, tuple(files))]


def _seconds(t_ms: np.ndarray) -> list[str]:
    """Unix seconds with millisecond digits, exactly (no float formatting)."""
    return [f"{m // 1000}.{m % 1000:03d}" for m in t_ms.tolist()]


def _csv(path: Path, header: str, rows: list[str]) -> None:
    path.write_text("\n".join([header, *rows]) + "\n")


def control_rows(truth: LogTruth) -> tuple[list[str], int]:
    """The control table's rows (see the module docstring) and how many."""
    t_ms = np.round((truth.odom.stamp_ns + CONTROL_SHIFT_NS) / 1e6).astype(np.int64)
    stamp_s = _seconds(t_ms)
    true_ns = t_ms * 1_000_000 - CONTROL_SHIFT_NS
    x, y, yaw = truth.poses.at(true_ns)
    # dt exactly as the reader computes it from the parsed column.
    t_s = np.array([float(s) for s in stamp_s]) - CONTROL_SHIFT_NS / 1e9
    dt = np.diff(t_s)
    angular = np.append(np.diff(yaw) / (MAX_W_RADPS * dt), 0.0)
    heading = yaw[1:]
    chord = np.cos(heading) * np.diff(x) + np.sin(heading) * np.diff(y)
    linear = np.append(chord / (MAX_V_MPS * dt), 0.0)
    v_true = np.append(np.hypot(np.diff(x), np.diff(y)) * np.sign(chord) / dt, 0.0)
    w_true = np.append(np.diff(yaw) / dt, 0.0)
    rpm_per_mps = 60.0 / (2 * math.pi * WHEEL_R_M)
    left = np.round((v_true - w_true * TRACK_M / 2) * rpm_per_mps).astype(int)
    right = np.round((v_true + w_true * TRACK_M / 2) * rpm_per_mps).astype(int)
    rows = [
        f"{lin!r},{ang!r},{lt},{rt},{lt},{rt},{s}"
        for lin, ang, lt, rt, s in zip(linear.tolist(), angular.tolist(), left.tolist(), right.tolist(), stamp_s)
    ]
    return rows, len(rows)


def _imu_rows(truth: LogTruth) -> list[str]:
    theta_enu = truth.odom_to_enu[0]
    rows = []
    t0, t1 = truth.poses.t0_ns, truth.poses.t_end_ns
    for t_ns in range(t0 + 500_000_000, t1, 1_000_000_000):
        acc = []
        for k in range(10):
            ta = t_ns + k * 100_000_000
            if ta > t1:
                break
            acc.append([1.0, 0.0, 0.0, round(ta / 1e9, 3)])
        _, _, yaw = truth.poses.at(t_ns)
        _, w = truth.poses.velocity_at(t_ns)
        h = float(yaw) + theta_enu - math.pi / 2
        compass = [[1500, round(1000 * math.sin(h)), round(1000 * math.cos(h)), round(t_ns / 1e9, 3)]]
        gyro = [[round(math.degrees(float(w)), 3), 0.0, 0.0, round(t_ns / 1e9, 3)]]
        cells = (json.dumps(acc), json.dumps(gyro), json.dumps(compass))
        rows.append(",".join('"' + c.replace('"', '""') + '"' for c in cells))
    return rows


def _write_segment(path: Path, packets: list[av.Packet], width: int, height: int) -> None:
    with av.open(str(path), "w", format="mpegts", options={"fflags": "+bitexact"}) as container:
        stream = container.add_stream("h264", rate=20)
        stream.width, stream.height = width, height
        stream.time_base = Fraction(1, TS_HZ)
        for packet in packets:
            packet.stream = stream
            container.mux(packet)


def write_log(out: Path, job: LogJob, truth: LogTruth, renderer: Renderer, jpeg_quality: int, on_frame) -> dict:
    """Write one ride (module docstring) under a temporary name, then rename it into place."""
    final = out / job.path
    tmp = final.with_name(f".{final.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "recordings").mkdir(parents=True)
    names = table_names()
    rows, n_control = control_rows(truth)
    _csv(tmp / names["control"], "linear,angular,rpm_1,rpm_2,rpm_3,rpm_4,timestamp", rows)

    frame_ms = np.round(truth.camera.stamp_ns / 1e6).astype(np.int64)
    frame_ns = frame_ms * 1_000_000  # rendered at the time the table says
    stamps = _seconds(frame_ms)
    _csv(tmp / names["camera"], "frame_id,timestamp", [f"{k},{s}" for k, s in enumerate(stamps)])

    n_gps = 0
    gps_rows = []
    if truth.gps is not None:
        gps, lat_deg, lon_deg, status = truth.gps_fixes()
        for t_ns, lat, lon, st in zip(gps.stamp_ns.tolist(), lat_deg.tolist(), lon_deg.tolist(), status):
            if st >= 0:
                gps_rows.append(f"{lat!r},{lon!r},{round(t_ns / 1e6)}")
        n_gps = len(gps_rows)
    _csv(tmp / names["gps"], "latitude,longitude,timestamp", gps_rows)
    _csv(tmp / names["imu"], "accelerometer,gyroscope,compass", _imu_rows(truth))

    cam = renderer.camera
    seg_names = segment_names(truth.spec.duration_s, truth.spec.t0_ns)
    seg_of = ((frame_ns - truth.spec.t0_ns) // (SEGMENT_S * 1_000_000_000)).astype(int)
    playlist = ["#EXTM3U", "#EXT-X-VERSION:3", "#EXT-X-MEDIA-SEQUENCE:0", f"#EXT-X-TARGETDURATION:{SEGMENT_S}"]
    for k, name in enumerate(seg_names):
        idx = np.flatnonzero(seg_of == k)
        encoder = h264_encoder(cam.width, cam.height, 20)  # each segment opens with an IDR
        packets = []
        for i in idx.tolist():
            x, y, yaw = truth.poses.at(int(frame_ns[i]))
            image = renderer.render(float(x), float(y), float(yaw), (int(frame_ns[i]) - truth.spec.t0_ns) * 1e-9)
            frame = av.VideoFrame.from_ndarray(image, format="bgr24").reformat(format="yuv420p")
            frame.pts = i
            packets += encoder.encode(frame)
            if on_frame:
                on_frame()
        packets += encoder.encode(None)
        for packet in packets:  # PTS on one 90 kHz clock from the capture times
            pts = round((int(frame_ns[packet.pts]) - int(frame_ns[0])) * TS_HZ / 1e9)
            packet.time_base = Fraction(1, TS_HZ)
            packet.pts = packet.dts = pts
        _write_segment(tmp / "recordings" / name, packets, cam.width, cam.height)
        seg_s = min(SEGMENT_S, truth.spec.duration_s - k * SEGMENT_S)
        playlist += [f"#EXTINF:{seg_s:.3f},", name]
    playlist.append("#EXT-X-ENDLIST")
    (tmp / "recordings" / playlist_name()).write_text("\n".join(playlist) + "\n")

    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return {"front_camera": len(frame_ns), "odometry": n_control - 1, "gps": n_gps}
