"""Constrained K-means trajectory anchors: exact size-constrained assignment at scale.

Public API (normalised units unless stated):
- fit_constrained_kmeans(X (N, T, 3), k, size_min, size_max, seed, sample_size, ...) -> AnchorFit
- fit_constrained_kmeans_dask(X: dask array (N, T, 3), ...) -> AnchorFit
- fit_constrained_kmeans_cluster(client, block futures, block rows, T, ...) -> AnchorFit (the
  passes as tasks on a dask.distributed cluster's workers; scatter_blocks puts rows there)
- constrained_assign(X (N, F), centers (K, F), size_min, size_max) -> (labels, prices)
- evaluate_anchors(traj, anchors, labels, scale_m) -> AnchorEvaluation (metrics in metres)
- nearest anchor of a trajectory: fleetdata.schemas.trajectory.nearest_anchor (the one definition)
- write_anchors(out_dir, fit, scales_m, evaluation, data_hash) -> written paths
- trajectory_hash(X) -> sha256 hex
- stage.run_anchors(build root, episode ids, registry, k, seed, sample_size) -> AnchorsResult: the
  build's anchors stage (reads samples/, writes anchors/)
"""

from .assign import constrained_assign
from .io import trajectory_hash, write_anchors
from .kmeans import (
    AnchorFit,
    fit_constrained_kmeans,
    fit_constrained_kmeans_cluster,
    fit_constrained_kmeans_dask,
    scatter_blocks,
)
from .metrics import AnchorEvaluation, AnchorMetrics, evaluate_anchors

__all__ = [
    "AnchorEvaluation",
    "AnchorFit",
    "AnchorMetrics",
    "constrained_assign",
    "evaluate_anchors",
    "fit_constrained_kmeans",
    "fit_constrained_kmeans_cluster",
    "fit_constrained_kmeans_dask",
    "scatter_blocks",
    "trajectory_hash",
    "write_anchors",
]
