"""Write a synthetic trajectory in the GNM processed layout (what GNM/ViNT's ``process_bags.py`` makes).

``<folder>/traj_data.pkl``: ``{"position": (N, 2) float64 metres, "yaw": (N,) float64 radians}``
in the trajectory's odom frame, one entry per image; ``<folder>/<i>.jpg``: the camera image at
the same time. The layout carries no timestamps: entry i is ``i / rate_hz`` s after the first, so
the truth's camera must be exactly periodic (no jitter, no drops). Written under a temporary name,
then renamed.
"""

from __future__ import annotations

import os
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from fleetdata.pipeline.sample_data.logs import LogTruth
from fleetdata.pipeline.sample_data.render import Renderer


def write_gnm_folder(
    path: Path, truth: LogTruth, renderer: Renderer, jpeg_quality: int = 90, on_frame: Callable[[], None] | None = None
) -> dict[str, int]:
    """One trajectory folder; returns counts (``images``, ``traj_data``)."""
    stamps = truth.camera.stamp_ns
    if len(stamps) > 1 and len(np.unique(np.diff(stamps))) != 1:
        raise ValueError("the GNM layout has no timestamps: its camera must be exactly periodic")
    tmp = path.with_name(f".{path.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    position, yaw = [], []
    for i, t_ns in enumerate(stamps.tolist()):
        x, y, heading = truth.poses.at(t_ns)
        position.append((float(x), float(y)))
        yaw.append(float(np.angle(np.exp(1j * heading))))  # GNM stores the wrapped heading
        image = renderer.render(float(x), float(y), float(heading), (t_ns - truth.spec.t0_ns) * 1e-9)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        (tmp / f"{i}.jpg").write_bytes(jpeg.tobytes())
        if on_frame:
            on_frame()
    with (tmp / "traj_data.pkl").open("wb") as fh:
        pickle.dump(
            {"position": np.array(position, np.float64).reshape(-1, 2), "yaw": np.array(yaw, np.float64)},
            fh,
            protocol=4,
        )
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return {"images": len(stamps), "traj_data": len(stamps)}
