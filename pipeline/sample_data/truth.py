"""Ground-truth sidecars of synthetic logs: what really happened, for tests to check against.

Per log ``NAME`` under ``OUT/truth/``:
- ``NAME.poses.parquet``: true poses on the 200 Hz command grid (t_ns, x_m, y_m, yaw_rad unwrapped,
  v_mps, w_radps) in the log's odom frame; between rows the robot moves on an exact arc, so
  :func:`load_true_poses` returns a :class:`TruePoses` whose ``at()`` is exact at any time.
- ``NAME.plans.parquet`` (fleet): every published plan (stamp_ns, t_ns, x_m, y_m, yaw_rad).
- ``NAME.json``: the spec, camera calibration and mount, odom->ENU transform, GPS origin, camera
  stamps and dropped frames, interventions, control-mode glitches, behaviour spans.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.pipeline.sample_data.logs import LogTruth
from fleetdata.pipeline.sample_data.trajectory import TruePoses
from fleetdata.storage.atomic import write_json_atomic, write_parquet_atomic


def truth_files(name: str) -> dict[str, str]:
    """Every sidecar a log ``name`` may have, relative to OUT (``plans`` only for logs with plans)."""
    return {
        "poses": f"truth/{name}.poses.parquet",
        "meta": f"truth/{name}.json",
        "plans": f"truth/{name}.plans.parquet",
    }


def write_truth(truth_dir: Path, truth: LogTruth, calibration: dict) -> dict[str, str]:
    """Write the sidecars of one log; returns their paths relative to ``truth_dir``'s parent."""
    name = truth.spec.name
    p = truth.poses
    poses = pa.table(
        {"t_ns": p.t_ns, "x_m": p.x_m, "y_m": p.y_m, "yaw_rad": p.yaw_rad, "v_mps": p.v_mps, "w_radps": p.w_radps},
        metadata={"frame": "odom", "dt_ns": str(p.dt_ns), "t0_ns": str(p.t0_ns)},
    )
    every = truth_files(name)
    files = {k: every[k] for k in ("poses", "meta")}
    write_parquet_atomic(poses, truth_dir / f"{name}.poses.parquet")
    if truth.plans:
        plans = pa.table(
            {
                "stamp_ns": np.concatenate([np.full(len(pl.t_ns), pl.stamp_ns, dtype=np.int64) for pl in truth.plans]),
                "t_ns": np.concatenate([pl.t_ns for pl in truth.plans]),
                "x_m": np.concatenate([pl.x_m for pl in truth.plans]),
                "y_m": np.concatenate([pl.y_m for pl in truth.plans]),
                "yaw_rad": np.concatenate([pl.yaw_rad for pl in truth.plans]),
            },
            metadata={"frame": "odom"},
        )
        files["plans"] = every["plans"]
        write_parquet_atomic(plans, truth_dir / f"{name}.plans.parquet")
    s = truth.spec
    meta = {
        "name": name,
        "dataset": s.dataset,
        "embodiment": s.embodiment,
        "robot_instance": s.robot_instance,
        "duration_s": s.duration_s,
        "t0_ns": s.t0_ns,
        "seed": list(s.seed),
        "calibration": calibration,
        "odom_to_enu": {
            "theta_rad": truth.odom_to_enu[0],
            "east_m": truth.odom_to_enu[1],
            "north_m": truth.odom_to_enu[2],
        },
        "gps_origin": {"lat_deg": s.origin_lat_deg, "lon_deg": s.origin_lon_deg},
        "camera": {
            "topic": s.camera.topic,
            "rate_hz": s.camera.rate_hz,
            "stamp_ns": truth.camera.stamp_ns.tolist(),
            "dropped_stamp_ns": truth.dropped_frame_ns.tolist(),
        },
        "odom": {"topic": s.odom.topic, "rate_hz": s.odom.rate_hz, "count": int(len(truth.odom.stamp_ns))},
        "behaviours": [{"name": b, "start_s": a, "end_s": e} for b, a, e in truth.behaviours],
        "interventions": [
            {"start_ns": iv.start_ns, "end_ns": iv.end_ns, "kind": iv.kind} for iv in truth.interventions
        ],
        "control_blips_ns": truth.control_blips_ns,
        "files": files,
    }
    write_json_atomic(meta, truth_dir / f"{name}.json")
    return files


def load_true_poses(path: str | Path) -> TruePoses:
    """Read a ``*.poses.parquet`` sidecar back into an exact :class:`TruePoses`."""
    table = pq.read_table(path)
    md = table.schema.metadata
    col = {n: table.column(n).to_numpy() for n in table.column_names}
    return TruePoses(
        int(md[b"t0_ns"]), int(md[b"dt_ns"]), col["x_m"], col["y_m"], col["yaw_rad"], col["v_mps"], col["w_radps"]
    )
