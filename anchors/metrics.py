"""Anchor quality: how well K anchor trajectories cover the samples, in metres.

``evaluate_anchors(traj, anchors, labels, scale_m)``: traj (N, T, 3) normalised trajectories
(numpy, or dask with row chunks), anchors (K, T, 3) normalised, labels (N,) the constrained
assignment (None for samples the anchors were not fitted on: no cluster sizes), scale_m (N,)
metres per normalised xy unit of each sample (its dataset's s_d).
Per sample: ADE_k = s_i * mean_t ||xy_it - a_kt||, FDE_k = s_i * ||xy_iT - a_kT|| (metres);
minADE = min_k ADE_k, minFDE = min_k FDE_k (each minimised on its own, the usual definition).
The "nearest" anchor of a sample is the unconstrained argmin of the clustering metric (squared
normalised distance over xy, or xyθ with use_yaw; :func:`fleetdata.schemas.trajectory.nearest_anchor`): the
anchor id the data contract stores.
Work is chunked; the (piece, K, T) distance block is float32 (centimetre-level error at most).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from fleetdata.schemas.trajectory import nearest_anchor

from .blocks import DaskBlocks, NumpyBlocks, label_dtype
from .validate import check_trajectory_shape

PIECE = 512  # rows per float32 (piece, K, T) distance block: ~2.6 MB at K=64, T=20


@dataclass(frozen=True)
class AnchorMetrics:
    """Quality summary. Distances in metres; shares in [0, 1]; counts in samples (cluster sizes:
    None for samples outside the fit)."""

    n_samples: int
    min_ade_m: float
    min_fde_m: float
    share_min_ade_le_0_5m: float
    share_min_ade_le_1_0m: float
    cluster_size_min: int | None
    cluster_size_max: int | None
    nearest_count_min: int
    nearest_count_max: int

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class AnchorEvaluation:
    """metrics, and nearest (N,): the nearest anchor id of every sample (see module doc)."""

    metrics: AnchorMetrics
    nearest: np.ndarray


def _metrics_block(
    rows: np.ndarray, scale: np.ndarray, anchors: np.ndarray, use_yaw: bool
) -> tuple[float, float, int, int, np.ndarray]:
    """Sums of minADE and minFDE, counts within 0.5 m and 1 m, and nearest ids of one block."""
    k, horizon = anchors.shape[0], anchors.shape[1]
    traj = np.ascontiguousarray(rows, dtype=np.float64).reshape(-1, horizon, 3)
    scale = np.asarray(scale, dtype=np.float64)
    a32 = anchors[:, :, :2].astype(np.float32)
    sum_ade = sum_fde = 0.0
    n05 = n10 = 0
    nearest = np.empty(traj.shape[0], dtype=label_dtype(k))
    for s in range(0, traj.shape[0], PIECE):
        t = traj[s : s + PIECE]
        sc = scale[s : s + PIECE]
        d = np.linalg.norm(t[:, None, :, :2].astype(np.float32) - a32[None], axis=-1)
        ade = d.mean(axis=2).min(axis=1).astype(np.float64) * sc
        fde = d[:, :, -1].min(axis=1).astype(np.float64) * sc
        sum_ade += float(ade.sum())
        sum_fde += float(fde.sum())
        n05 += int((ade <= 0.5).sum())
        n10 += int((ade <= 1.0).sum())
        nearest[s : s + PIECE] = nearest_anchor(t, anchors, use_yaw)
    return sum_ade, sum_fde, n05, n10, nearest


def evaluate_anchors(
    traj: Any,
    anchors: np.ndarray,
    labels: np.ndarray | None,
    scale_m: Any,
    use_yaw: bool = False,
    chunk_size: int = 65_536,
    scheduler: Any = None,
) -> AnchorEvaluation:
    """Quality metrics of ``anchors`` for the samples ``traj``; see the module docstring.

    traj and scale_m may both be numpy or both dask arrays (scale_m is rechunked to traj's row
    chunks). Raises ValueError on shape mismatches, or non-positive in-memory scales.
    """
    check_trajectory_shape(traj.shape)
    n, horizon = int(traj.shape[0]), int(traj.shape[1])
    anchors = np.asarray(anchors, dtype=np.float64)
    if anchors.ndim != 3 or anchors.shape[1:] != (horizon, 3):
        raise ValueError(f"anchors must be (K, {horizon}, 3), got {anchors.shape}")
    labels = None if labels is None else np.asarray(labels)
    if (labels is not None and labels.shape != (n,)) or tuple(scale_m.shape) != (n,):
        shapes = f"{None if labels is None else labels.shape} and {tuple(scale_m.shape)}"
        raise ValueError(f"labels and scale_m must have shape ({n},), got {shapes}")
    blocks: DaskBlocks | NumpyBlocks
    if hasattr(traj, "dask"):
        rows = traj.rechunk({1: -1, 2: -1}).reshape(n, 3 * horizon)
        blocks = DaskBlocks(rows, scheduler)
        scale_parts = scale_m.rechunk((rows.chunks[0],)).to_delayed().ravel().tolist()
        per_block = [(p,) for p in scale_parts]
    else:
        blocks = NumpyBlocks(np.asarray(traj).reshape(n, 3 * horizon), chunk_size)
        scale = np.asarray(scale_m)  # blocks convert to float64: no N-row float64 copy here
        if not (scale > 0).all():
            raise ValueError("scale_m must be positive metres per normalised unit")
        o = blocks.offsets
        per_block = [(scale[o[i] : o[i + 1]],) for i in range(len(o) - 1)]
    return evaluate_blocks(blocks, per_block, anchors, labels, use_yaw)


def evaluate_blocks(
    blocks: Any, per_block: list[tuple], anchors: np.ndarray, labels: np.ndarray | None, use_yaw: bool = False
) -> AnchorEvaluation:
    """``evaluate_anchors`` over row blocks (NumpyBlocks, DaskBlocks or ClusterBlocks) of the
    trajectories as (n, 3T) rows; per_block[i] = (scale_m of block i's rows,). Partial sums are
    merged in block order, so the same blocks give the same bits wherever they run."""
    anchors = np.asarray(anchors, dtype=np.float64)
    n, k = int(blocks.n_rows), anchors.shape[0]
    parts = blocks.map(_metrics_block, anchors, use_yaw, per_block=per_block)
    nearest = np.concatenate([p[4] for p in parts])
    sizes = None if labels is None else np.bincount(labels, minlength=k)
    near_counts = np.bincount(nearest, minlength=k)
    metrics = AnchorMetrics(
        n_samples=n,
        min_ade_m=sum(p[0] for p in parts) / n,
        min_fde_m=sum(p[1] for p in parts) / n,
        share_min_ade_le_0_5m=sum(p[2] for p in parts) / n,
        share_min_ade_le_1_0m=sum(p[3] for p in parts) / n,
        cluster_size_min=None if sizes is None else int(sizes.min()),
        cluster_size_max=None if sizes is None else int(sizes.max()),
        nearest_count_min=int(near_counts.min()),
        nearest_count_max=int(near_counts.max()),
    )
    return AnchorEvaluation(metrics=metrics, nearest=nearest)
