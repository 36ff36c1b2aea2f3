"""Sample PhysicalAI-Autonomous-Vehicles release: one 20 s clip of a car, laid out as the reader reads it.

The Hugging Face layout (the devkit's ``features.csv``), with the chunk zips unpacked each into a
folder of the zip's stem, member names kept (see :mod:`fleetdata.pipeline.logs.releases.physical_ai_av`):

- ``features.csv`` (``feature`` index, ``directory``, ``chunk_path``, ``clip_files_in_zip`` JSON),
  ``clip_index.parquet`` (``clip_id`` index, ``chunk``), ``metadata/feature_presence.parquet``
  (``clip_id`` index, one bool per feature), ``metadata/data_collection.parquet`` (``clip_id``
  index, ``country``, ``month``, ``hour_of_day``, ``platform_class``): what the devkit's
  ``PhysicalAIAVDatasetInterface`` loads first;
- ``camera/camera_front_wide_120fov/camera_front_wide_120fov.chunk_0000/``:
  ``<clip>.camera_front_wide_120fov.mp4``
  (H.264 High, 30 fps, constant rate, 2 B-frames between references in closed GOPs of 1 s,
  libx264 single-threaded, muxed ``+bitexact`` with ``+faststart``) and
  ``<clip>.camera_front_wide_120fov.timestamps.parquet``
  (``timestamp`` int64 us, the capture time of each frame in presentation order);
- ``labels/egomotion/egomotion.chunk_0000/<clip>.egomotion.parquet``: 100 Hz, ``timestamp`` int64 us,
  ``qx qy qz qw x y z vx vy vz ax ay az curvature`` float64 (the true rig pose: planar, so the
  quaternion is a pure yaw);
- ``calibration/camera_intrinsics/camera_intrinsics.chunk_0000.parquet`` ((``clip_id``,
  ``camera_name``) index, ``width height`` int64, ``cx cy fw_poly_0..4 bw_poly_0..4`` float64) and
  ``calibration/sensor_extrinsics/sensor_extrinsics.chunk_0000.parquet`` ((``clip_id``,
  ``sensor_name``) index, ``qx qy qz qw`` float64, ``x y z`` float32 as the release's wiki states).

The camera is an f-theta lens of ~120 degrees across the image, 16:9, on the windshield
(1.7 m ahead of the rear axle, 1.45 m up); the bw polynomial is the least-squares inverse of the
fw one over the image, as a calibration tool fits it.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow as pa
from scipy.spatial.transform import Rotation

from fleetdata.pipeline.logs.releases.physical_ai_av import CAMERA, layout_paths
from fleetdata.pipeline.sample_data.jobs import LogJob, SampleDataConfig, instance_rng, log_seconds
from fleetdata.pipeline.sample_data.logs import LogSpec, SensorSpec
from fleetdata.pipeline.sample_data.writers import Topics
from fleetdata.pipeline.video.camera import CameraMount, FTheta
from fleetdata.storage.atomic import write_parquet_atomic

FOLDER = "physical_ai_av"
DATASET = "physical_ai_av"
ROBOT = "pai-hyperion8-01"
RATE_HZ = 30
EGO_RATE_HZ = 100.0
GOP = 30  # a keyframe each second
B_FRAMES = 2
CHUNK = 0
T0_NS = 1_727_000_000_000_000_000  # September 2024, a whole microsecond
POLY = 4


def clip_id(seed: int, k: int) -> str:
    """A UUID (the release's clip ids are UUIDs) fixed by the seed."""
    return str(uuid.UUID(bytes=hashlib.sha256(f"pai:{seed}:{k}".encode()).digest()[:16], version=4))


def lens(width: int, height: int, rng: np.random.Generator) -> FTheta:
    """An f-theta front-wide lens for width x height images: r = f (t - 0.045 t^3 + 0.004 t^5 ...)
    with f such that the image spans ~120 degrees horizontally; bw fitted to invert fw."""
    f = 0.455 * width * (1 + rng.normal(0.0, 0.01))
    fw = (0.0, f, 0.0, -0.05 * f * (1 + rng.normal(0.0, 0.02)), 0.004 * f)
    cx = (width - 1) / 2 + rng.normal(0.0, 0.003 * width)
    cy = (height - 1) / 2 + rng.normal(0.0, 0.003 * width)
    r_corner = float(np.hypot(max(cx + 0.5, width - 0.5 - cx), max(cy + 0.5, height - 0.5 - cy)))
    theta = np.linspace(0.0, 1.6, 800)
    r = np.polynomial.polynomial.polyval(theta, fw)
    keep = r <= 1.05 * r_corner
    bw = np.polynomial.polynomial.polyfit(r[keep], theta[keep], POLY)
    return FTheta(width, height, float(cx), float(cy), fw, tuple(float(c) for c in bw))


def plan_jobs(cfg: SampleDataConfig) -> list[LogJob]:
    rng = instance_rng(cfg.seed, ROBOT)
    width = cfg.width
    height = max(36, round(width * 9 / 16))
    camera = lens(width, height, rng)
    jit = lambda sigma: float(rng.normal(0.0, sigma))  # noqa: E731
    mount = CameraMount(1.70 + jit(0.01), jit(0.005), 1.45 + jit(0.01), jit(0.003), 0.03 + jit(0.005), jit(0.003))
    clip = clip_id(cfg.seed, 0)
    chunk = f"chunk_{CHUNK:04d}"
    rel = f"{FOLDER}/camera/{CAMERA}/{CAMERA}.{chunk}/{clip}.{CAMERA}.mp4"
    files = layout_paths(Path(rel))
    spec = LogSpec(
        name=f"pai_{clip[:8]}",
        dataset=DATASET,
        embodiment="passenger_car",
        robot_instance=ROBOT,
        duration_s=log_seconds(cfg, 20.0),
        t0_ns=T0_NS,
        camera=SensorSpec(CAMERA, float(RATE_HZ), stamp_jitter_ms=0.0, latency_ms=0.0, latency_jitter_ms=0.0),
        odom=SensorSpec("egomotion", EGO_RATE_HZ, stamp_jitter_ms=0.0, latency_ms=0.0, latency_jitter_ms=0.0),
        seed=(cfg.seed, 11, 0),
        origin_lat_deg=37.37,
        origin_lon_deg=-121.96,
    )
    others = [str(p) for k, p in files.items() if k != "video"]
    meta = [f"{FOLDER}/features.csv", f"{FOLDER}/clip_index.parquet"]
    meta += [f"{FOLDER}/metadata/feature_presence.parquet", f"{FOLDER}/metadata/data_collection.parquet"]
    calibration = {"robot_instance": ROBOT, "dataset": DATASET, "camera": camera.to_dict(), "mount": mount.to_dict()}
    return [LogJob(spec, FOLDER, rel, Topics(CAMERA, "egomotion"), calibration, tuple(others + meta))]


def _encoder_stream(container, width: int, height: int):
    stream = container.add_stream(
        "libx264",
        rate=RATE_HZ,
        options={
            "preset": "veryfast",
            "crf": "23",
            "threads": "1",
            "x264-params": f"keyint={GOP}:min-keyint={GOP}:scenecut=0:bframes={B_FRAMES}:b-adapt=0:"
            "b-pyramid=none:open-gop=0",
        },
    )
    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
    stream.codec_context.time_base = Fraction(1, RATE_HZ)
    return stream


def _write_mp4(path: Path, truth, renderer, stamps_ns: np.ndarray, on_frame) -> int:
    tmp = path.with_name(f".{path.name}.tmp")
    cam = renderer.camera
    packets = 0
    # faststart: the index first, as files meant for streaming (the devkit's maybe_stream) are laid out.
    options = {"movflags": "+faststart"}
    with av.open(str(tmp), "w", format="mp4", options=options, container_options={"fflags": "+bitexact"}) as container:
        stream = _encoder_stream(container, cam.width, cam.height)
        for i, stamp in enumerate(stamps_ns):
            x, y, yaw = truth.poses.at(int(stamp))
            image = renderer.render(float(x), float(y), float(yaw), (int(stamp) - truth.spec.t0_ns) * 1e-9)
            frame = av.VideoFrame.from_ndarray(image, format="bgr24").reformat(format="yuv420p")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
                packets += 1
            if on_frame:
                on_frame()
        for packet in stream.encode(None):
            container.mux(packet)
            packets += 1
    os.replace(tmp, path)
    return packets


def _egomotion(truth) -> pa.Table:
    t_ns = truth.odom.stamp_ns.astype(np.int64)
    x, y, yaw = (np.asarray(a, dtype=np.float64) for a in truth.poses.at(t_ns))
    v, w = (np.asarray(a, dtype=np.float64) for a in truth.poses.velocity_at(t_ns))
    dt_s = np.gradient(t_ns * 1e-9)
    vx, vy = v * np.cos(yaw), v * np.sin(yaw)
    zeros = np.zeros_like(x)
    curvature = np.divide(w, v, out=np.zeros_like(w), where=np.abs(v) > 1e-3)
    columns = {
        "timestamp": (t_ns // 1000).astype(np.int64),
        "qx": zeros,
        "qy": zeros,
        "qz": np.sin(yaw / 2),
        "qw": np.cos(yaw / 2),
        "x": x,
        "y": y,
        "z": zeros,
        "vx": vx,
        "vy": vy,
        "vz": zeros,
        "ax": np.gradient(vx) / dt_s,
        "ay": np.gradient(vy) / dt_s,
        "az": zeros,
        "curvature": curvature,
    }
    return pa.table(columns)


def _indexed(df: pd.DataFrame, index: list[str]) -> pa.Table:
    """A table with a pandas index (what the devkit's ``pd.read_parquet(...).loc[...]`` expects)."""
    return pa.Table.from_pandas(df.set_index(index), preserve_index=True)


def _calibration_tables(job: LogJob, clip: str) -> tuple[pa.Table, pa.Table]:
    camera = FTheta.from_dict(job.calibration["camera"])
    mount = CameraMount.from_dict(job.calibration["mount"])
    intr = {"clip_id": [clip], "camera_name": [CAMERA], "width": [camera.width], "height": [camera.height]}
    intr |= {"cx": [camera.cx], "cy": [camera.cy]}
    intr |= {f"bw_poly_{i}": [c] for i, c in enumerate(camera.bw_poly)}
    intr |= {f"fw_poly_{i}": [c] for i, c in enumerate(camera.fw_poly)}
    intrinsics = pd.DataFrame(intr).astype({"width": "int64", "height": "int64"})
    T = mount.T_base_optical()
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()  # scalar last, as the release
    extrinsics = pd.DataFrame(
        {
            "clip_id": [clip],
            "sensor_name": [CAMERA],
            "qx": [qx],
            "qy": [qy],
            "qz": [qz],
            "qw": [qw],
            "x": np.array([T[0, 3]], dtype=np.float32),
            "y": np.array([T[1, 3]], dtype=np.float32),
            "z": np.array([T[2, 3]], dtype=np.float32),
        }
    )
    return _indexed(intrinsics, ["clip_id", "camera_name"]), _indexed(extrinsics, ["clip_id", "sensor_name"])


def features_csv() -> str:
    """The devkit's feature table for the features this sample carries."""
    zipped = {
        CAMERA: (
            "camera",
            f"camera/{CAMERA}/{CAMERA}.chunk_{{chunk_id:04d}}.zip",
            {"video": f"{{clip_id}}.{CAMERA}.mp4", "frame_timestamps": f"{{clip_id}}.{CAMERA}.timestamps.parquet"},
        ),
        "egomotion": (
            "labels",
            "labels/egomotion/egomotion.chunk_{chunk_id:04d}.zip",
            {"egomotion": "{clip_id}.egomotion.parquet"},
        ),
    }
    flat = {
        name: ("calibration", f"calibration/{name}/{name}.chunk_{{chunk_id:04d}}.parquet", None)
        for name in ("camera_intrinsics", "sensor_extrinsics")
    }
    rows = [
        {"feature": k, "directory": d, "chunk_path": p, "clip_files_in_zip": None if m is None else json.dumps(m)}
        for k, (d, p, m) in (zipped | flat).items()
    ]
    return pd.DataFrame(rows).to_csv(index=False, lineterminator="\n")


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _write_metadata(root: Path, clip: str) -> None:
    _write_text(root / "features.csv", features_csv())
    index = pd.DataFrame({"clip_id": [clip], "chunk": [CHUNK]}).astype({"chunk": "int64"})
    write_parquet_atomic(_indexed(index, ["clip_id"]), root / "clip_index.parquet")
    (root / "metadata").mkdir(parents=True, exist_ok=True)
    presence = {"clip_id": [clip]} | {
        k: [True] for k in (CAMERA, "egomotion", "camera_intrinsics", "sensor_extrinsics")
    }
    write_parquet_atomic(_indexed(pd.DataFrame(presence), ["clip_id"]), root / "metadata" / "feature_presence.parquet")
    collection = pd.DataFrame(
        {
            "clip_id": [clip],
            "country": ["United States"],
            "month": [9],
            "hour_of_day": [14],
            "platform_class": ["hyperion_8"],
        }
    ).astype({"month": "int64", "hour_of_day": "int64"})
    write_parquet_atomic(_indexed(collection, ["clip_id"]), root / "metadata" / "data_collection.parquet")


def write_log(out: Path, job: LogJob, truth, renderer, jpeg_quality: int, on_frame) -> dict[str, int]:
    files = {k: Path(out) / p for k, p in layout_paths(Path(job.path)).items()}
    root = Path(out) / FOLDER
    clip = files["video"].name[: -len(f".{CAMERA}.mp4")]
    for path in files.values():
        path.parent.mkdir(parents=True, exist_ok=True)
    stamps_ns = truth.camera.stamp_ns.astype(np.int64)
    packets = _write_mp4(files["video"], truth, renderer, stamps_ns, on_frame)
    # Microsecond stamps, as the release: the nearest microsecond of each capture time.
    stamps_us = (stamps_ns + 500) // 1000
    write_parquet_atomic(pa.table({"timestamp": stamps_us.astype(np.int64)}), files["frame_timestamps"])
    ego = _egomotion(truth)
    write_parquet_atomic(ego, files["egomotion"])
    intrinsics, extrinsics = _calibration_tables(job, clip)
    write_parquet_atomic(intrinsics, files["camera_intrinsics"])
    write_parquet_atomic(extrinsics, files["sensor_extrinsics"])
    _write_metadata(root, clip)
    return {CAMERA: packets, "egomotion": ego.num_rows}
