"""WebDataset form of preference pairs: one tar per log, written atomically, same rows same bytes.

Members per pair, key ``pair_id`` (dot-free, so ``webdataset`` groups them into one sample), in
this order:

- ``<key>.json``: pair_id, episode_id, tick, t_ns, intervention_index, robot_instance,
  dataset_id, embodiment_id, h_plus, h_minus, plan_age_ns, n_frames (compact, sorted keys);
- ``<key>.x_plus_m.npy`` / ``<key>.x_minus_m.npy``: little-endian float32 [20, 3] (dx, dy, dθ in
  m, m, rad; robot frame at the pair's tick);
- ``<key>.x_plus_valid.npy``: bool [20], the waypoints of x+ the human drove (at or before the
  hand-back); x+ is 0 where false and a trainer must mask those out;
- ``<key>.frame0000.jpg`` … ``frame<n-1>.jpg``: the context frames, ticks t-10 … t.

USTAR headers with mtime 0, uid/gid 0, empty owner names, mode 0644.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa

from fleetdata.schemas.shard_format.writer import tar_end, tar_member
from fleetdata.schemas.tables import HORIZON_WAYPOINTS
from fleetdata.storage.atomic import temp_path

_META = (
    "pair_id",
    "episode_id",
    "tick",
    "t_ns",
    "intervention_index",
    "robot_instance",
    "dataset_id",
    "embodiment_id",
    "h_plus",
    "h_minus",
    "plan_age_ns",
)


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _traj_npy(flat: list[float]) -> bytes:
    """A flattened trajectory as float32 [20, 3]."""
    return _npy(np.asarray(flat, "<f4").reshape(HORIZON_WAYPOINTS, 3))


def pair_members(row: dict) -> list[tuple[str, bytes]]:
    """The tar members of one PREFERENCE_PAIRS row (as a Python dict), in their fixed order."""
    key = row["pair_id"]
    if "." in key or "/" in key:
        raise ValueError(f"pair id {key!r} contains '.' or '/': not usable as a WebDataset key")
    frames = row["context_frames"]
    meta = {k: row[k] for k in _META} | {"n_frames": len(frames)}
    members = [
        (f"{key}.json", json.dumps(meta, sort_keys=True, separators=(",", ":")).encode()),
        (f"{key}.x_plus_m.npy", _traj_npy(row["x_plus_m"])),
        (f"{key}.x_plus_valid.npy", _npy(np.asarray(row["x_plus_valid"], bool))),
        (f"{key}.x_minus_m.npy", _traj_npy(row["x_minus_m"])),
    ]
    return members + [(f"{key}.frame{i:04d}.jpg", jpeg) for i, jpeg in enumerate(frames)]


def _rows(pairs: pa.Table, batch_rows: int = 64) -> Iterator[dict]:
    for batch in pairs.to_batches(max_chunksize=batch_rows):
        yield from batch.to_pylist()


def write_pairs_tar(pairs: pa.Table, path: Path) -> int:
    """Write ``pairs`` (PREFERENCE_PAIRS rows) as a WebDataset tar at ``path`` atomically;
    returns the number of samples."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    size = 0
    with open(tmp, "wb") as fh:
        for row in _rows(pairs):
            for name, data in pair_members(row):
                size += fh.write(tar_member(name, data))
        fh.write(tar_end(size))
    os.replace(tmp, path)
    return pairs.num_rows
