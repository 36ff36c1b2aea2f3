"""Writing the anchor artefacts, atomically, and hashing the input they came from.

``write_anchors(out_dir, fit, scales_m, evaluation=None, data_hash=None)`` writes into out_dir
(e.g. build/<name>/anchors/):
- anchors.npy: (K, T, 3) float64 anchors in normalised units (xy / s_d, θ / π);
- anchors_m.npz: one (K, T, 3) array per dataset in metres and radians (xy * s_d, θ * π);
- assignment.npz: ``constrained`` (N,) the size-constrained cluster of every sample, and, with an
  evaluation, ``nearest`` (N,) its nearest anchor (the id the sample table stores);
- anchors.json: K, dims, seed, size bounds, fit settings, data hash, metrics (of the samples the
  anchors were fitted on), ``metrics_by_split`` (the same metrics per split: in-sample for the
  fitted splits, held out for the others), ``fitted_on`` (the splits, episodes and samples of the
  fit) and the sha256 of each file above.
Every file goes to a temporary name in out_dir first and is then os.replace()d, so a reader sees
either the old or the new file, never a partial one; anchors.json is written last.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fleetdata.schemas.trajectory import traj_in_metres
from fleetdata.storage.atomic import write_bytes_atomic

from .kmeans import AnchorFit
from .metrics import AnchorEvaluation, AnchorMetrics

FORMAT_VERSION = 2  # 2: fitted on train only; metrics_by_split, fitted_on
HASH_ROWS = 65_536  # rows per hashed block; fixed, so the hash does not depend on chunking


def _write(path: Path, data: bytes) -> str:
    """Write bytes atomically (:func:`fleetdata.storage.atomic.write_bytes_atomic`); returns their sha256."""
    write_bytes_atomic(data, path)
    return hashlib.sha256(data).hexdigest()


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    # mypy matches **arrays against savez's keyword allow_pickle: bool; the keys are array names.
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _block_digest(block: np.ndarray, dtype: np.dtype | None = None) -> bytes:
    block = np.ascontiguousarray(block, dtype=dtype)
    return hashlib.sha256(block.tobytes()).digest()


def trajectory_hash(X: Any, dtype: Any = None) -> str:
    """sha256 of an (N, ...) array's dtype, shape and values (numpy, or dask computed per
    block); identical for the same values however the dask array is chunked. ``dtype``: hash
    the values as cast to this dtype, one block at a time (e.g. float32 samples hashed as the
    float64 array they equal, without the float64 copy); None: X's own dtype."""
    dtype = np.dtype(X.dtype if dtype is None else dtype)
    n = int(X.shape[0])
    if hasattr(X, "dask"):
        import dask

        rows = X.rechunk({0: HASH_ROWS, **{a: -1 for a in range(1, X.ndim)}})
        digests = dask.compute(*[dask.delayed(_block_digest)(b, dtype) for b in rows.to_delayed().ravel()])
    else:
        digests = [_block_digest(X[s : s + HASH_ROWS], dtype) for s in range(0, n, HASH_ROWS)]
    return hash_of_digests(dtype, X.shape, digests)


def block_digest(block: np.ndarray, dtype: Any = None) -> bytes:
    """Digest of one HASH_ROWS-row block (the last may be shorter) as cast to ``dtype``, for
    ``hash_of_digests`` (e.g. computed where the block is)."""
    return _block_digest(block, None if dtype is None else np.dtype(dtype))


def hash_of_digests(dtype: Any, shape: tuple, digests: list[bytes]) -> str:
    """``trajectory_hash`` of an array of ``shape`` from its blocks' digests, in row order."""
    h = hashlib.sha256(f"{np.dtype(dtype).str}|{tuple(int(d) for d in shape)}".encode())
    for d in digests:
        h.update(d)
    return h.hexdigest()


def write_anchors(
    out_dir: str | os.PathLike,
    fit: AnchorFit,
    scales_m: dict[str, float],
    evaluation: AnchorEvaluation | None = None,
    data_hash: str | None = None,
    metrics_by_split: dict[str, AnchorMetrics] | None = None,
    fitted_on: dict | None = None,
) -> dict[str, Path]:
    """Write the anchor artefacts of ``fit`` (see module docstring); returns name -> path.

    scales_m: dataset id -> s_d, metres per normalised xy unit. data_hash: hash of the input
    (e.g. ``trajectory_hash``), recorded in anchors.json, as are ``metrics_by_split`` and
    ``fitted_on`` (the stage's record of which splits the fit saw).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if evaluation is not None and evaluation.nearest.shape != fit.labels.shape:
        raise ValueError("evaluation and fit cover different numbers of samples")
    metres = {str(name): traj_in_metres(fit.anchors, float(s)) for name, s in scales_m.items()}
    assignment = {"constrained": fit.labels}
    if evaluation is not None:
        assignment["nearest"] = evaluation.nearest
    files = {
        "anchors.npy": _npy_bytes(fit.anchors),
        "anchors_m.npz": _npz_bytes(metres),
        "assignment.npz": _npz_bytes(assignment),
    }
    digests = {name: _write(out / name, data) for name, data in files.items()}
    k, horizon = fit.anchors.shape[0], fit.anchors.shape[1]
    meta = {
        "format_version": FORMAT_VERSION,
        "k": k,
        "horizon": horizon,
        "dims": "xy_theta" if fit.use_yaw else "xy",
        "feature_dim": int(fit.centers.shape[1]),
        "units": {"anchors.npy": "normalised (xy / s_d, theta / pi)", "anchors_m.npz": "metres, radians (per dataset)"},
        "seed": fit.seed,
        "size_min": fit.size_min,
        "size_max": fit.size_max,
        "n_samples": fit.n_samples,
        "n_fit": fit.n_fit,
        "max_iter": fit.max_iter,
        "tol": fit.tol,
        "iterations": fit.iterations,
        "converged": fit.converged,
        "cost": fit.cost,
        "cluster_size_min": int(fit.sizes.min()),
        "cluster_size_max": int(fit.sizes.max()),
        "scales_m": {name: float(s) for name, s in scales_m.items()},
        "data_hash": data_hash,
        "metrics": None if evaluation is None else evaluation.metrics.to_dict(),
        "metrics_by_split": {s: m.to_dict() for s, m in (metrics_by_split or {}).items()},
        "fitted_on": fitted_on,
        "files": digests,
    }
    text = json.dumps(meta, indent=2, sort_keys=True).encode()
    _write(out / "anchors.json", text)
    return {name: out / name for name in [*files, "anchors.json"]}
