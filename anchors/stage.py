"""Anchors stage: the build's normalised samples -> K anchors and every sample's nearest anchor.

Reads ``samples/<episode_id>.parquet`` of the given episodes (schemas: samples; paths in
:mod:`fleetdata.schemas.layout`), fits constrained K-means on every sample, evaluates the fit and writes
under the build root: the anchor files of :mod:`fleetdata.anchors.io` in ``anchors/`` and
``anchors/assignment.parquet`` (episode_id, tick, anchor_id: the nearest anchor, the id the
shards carry). No samples: nothing is written and :func:`run_anchors` returns None.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.schemas import layout
from fleetdata.schemas.atomic import write_parquet_atomic
from fleetdata.schemas.registry import Registry

from .io import FORMAT_VERSION, trajectory_hash, write_anchors
from .kmeans import DEFAULT_K, fit_constrained_kmeans
from .metrics import evaluate_anchors

# What the stage writes for the same samples changes with the anchor files' format.
STAGE_VERSION = str(FORMAT_VERSION)

_COLUMNS = ["episode_id", "tick", "dataset_id", "split", "traj_norm", "scale_m"]


@dataclass(frozen=True)
class AnchorsResult:
    written: list[tuple[str, str, int | None]]  # (path relative to the build root, kind, rows)
    anchors_sha256: str  # of anchors/anchors.npy: what the anchors' readers are keyed by
    scales_m: dict[str, float]  # dataset name -> the scale its samples were normalised with
    k: int


def run_anchors(
    root: Path,
    episode_ids: Sequence[str],
    registry: Registry,
    *,
    k: int = DEFAULT_K,
    seed: int = 0,
    sample_size: int | None = None,
) -> AnchorsResult | None:
    """Fit, evaluate and write the anchors of the episodes' samples (module docstring)."""
    files = [root / layout.SAMPLES.format(episode_id=ep) for ep in episode_ids]
    table = pa.concat_tables([pq.read_table(f, columns=_COLUMNS) for f in files]) if files else None
    if table is None or table.num_rows == 0:
        return None
    traj = table.column("traj_norm").combine_chunks().flatten().to_numpy().reshape(-1, 20, 3).astype(np.float64)
    scale = table.column("scale_m").to_numpy().astype(np.float64)
    # Fit on every sample (anchors are a vocabulary of motions, not a predictor; fitting on all
    # splits keeps size_min meaningful for the assignment that the shards carry).
    fit = fit_constrained_kmeans(traj, k=min(k, len(traj)), seed=seed, sample_size=sample_size)
    evaluation = evaluate_anchors(traj, fit.anchors, fit.labels, scale)
    names = {d.id: d.name for d in registry.datasets.values()}
    ids = table.column("dataset_id").to_numpy()
    scales_m = {names[int(i)]: float(scale[ids == i][0]) for i in np.unique(ids)}
    written = write_anchors(root / layout.ANCHORS_DIR, fit, scales_m, evaluation, data_hash=trajectory_hash(traj))
    assignment = pa.table(
        {
            "episode_id": table.column("episode_id"),
            "tick": table.column("tick"),
            "anchor_id": pa.array(evaluation.nearest.astype(np.int16)),
        }
    )
    write_parquet_atomic(assignment, root / layout.ANCHOR_ASSIGNMENT)
    files_written = [(f"{layout.ANCHORS_DIR}/{p.name}", p.suffix.lstrip("."), None) for p in written.values()]
    files_written.append((layout.ANCHOR_ASSIGNMENT, "anchor_assignment", assignment.num_rows))
    digest = hashlib.sha256((root / layout.ANCHORS).read_bytes()).hexdigest()
    return AnchorsResult(files_written, digest, scales_m, int(fit.anchors.shape[0]))
