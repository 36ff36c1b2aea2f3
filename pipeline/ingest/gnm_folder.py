"""Read the GNM processed layout (one folder per trajectory: ``traj_data.pkl`` + ``0.jpg`` ...).

``traj_data.pkl`` holds ``position`` (N, 2) metres and ``yaw`` (N,) radians in the trajectory's
odom frame, one entry per image, sampled at a fixed rate (GNM's default 4 Hz). The layout has no
timestamps: stamps are synthesised as ``i / rate_hz`` from zero and the log is marked
``stamp_source='receive'`` (no header clock). Velocities are finite differences.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from pipeline.ingest.raw import FrameStream, PoseStream, RawLog, SourceError
from schemas.registry import DatasetDef


def read_gnm_folder(folder: Path, ds: DatasetDef, source: str, robot_instance: str, source_sha256: str) -> RawLog:
    pkl = folder / "traj_data.pkl"
    try:
        with pkl.open("rb") as fh:
            data = pickle.load(fh)  # noqa: S301 - GNM's own format; sources are trusted inputs
        pos = np.asarray(data["position"], dtype=np.float64).reshape(-1, 2)
        yaw = np.asarray(data["yaw"], dtype=np.float64).reshape(-1)
    except (OSError, pickle.UnpicklingError, KeyError, ValueError, EOFError) as exc:
        raise SourceError("unreadable", f"{source}: cannot read traj_data.pkl: {exc}") from exc
    n_images = len(list(folder.glob("*.jpg")))
    n = min(len(pos), len(yaw), n_images)
    if n < 2:
        raise SourceError("missing_topic", f"{source}: {n_images} images and {len(pos)} poses; need at least 2")
    rate_hz = ds.camera.rate_hz if ds.camera else 4.0
    stamp = np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    dt_s = 1.0 / rate_hz
    heading = np.stack([np.cos(yaw[:n]), np.sin(yaw[:n])], axis=1)
    v = np.gradient(pos[:n], dt_s, axis=0)
    return RawLog(source=source, dataset=ds.name, robot_instance=robot_instance, source_sha256=source_sha256,
                  stamp_source="receive",
                  odom=PoseStream(stamp, pos[:n, 0], pos[:n, 1], yaw[:n], np.sum(v * heading, axis=1),
                                  np.gradient(np.unwrap(yaw[:n]), dt_s)),
                  frames=FrameStream(stamp, np.arange(n), "jpeg", "*.jpg"), topics={"image": "*.jpg"})
