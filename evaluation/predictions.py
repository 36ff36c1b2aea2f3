"""The predictions file: a trajectory predictor's K candidates and scores per sample, as Parquet.

Schema :data:`fleetdata.schemas.tables.PREDICTIONS`: one row per sample, ``sample_key``
(:func:`fleetdata.schemas.shard_format.sample_key`), ``candidates`` (K·20·3 float32, flattened
[candidate][waypoint][dx, dy, dθ] in the robot frame at t, metres/metres/radians) and ``scores``
(K float32, finite). Every row has the same K. Rows for samples outside the evaluated split are
ignored (one file may cover several splits); a sample of the split without a row is an error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fleetdata.schemas.tables import HORIZON_WAYPOINTS, PREDICTIONS
from fleetdata.storage.atomic import write_parquet_atomic

_VALUES = HORIZON_WAYPOINTS * 3  # values per candidate


class PredictionsError(ValueError):
    """A predictions file that cannot be read, breaks its schema or lacks samples."""


def write_predictions(path: str | Path, keys: Sequence[str], candidates: np.ndarray, scores: np.ndarray) -> None:
    """Write ``candidates`` (N, K, 20, 3) and ``scores`` (N, K) of the samples ``keys`` (N,) to
    ``path`` atomically (module docstring). Raises ValueError on shapes that do not fit or
    non-finite scores."""
    candidates = np.asarray(candidates, np.float32)
    scores = np.asarray(scores, np.float32)
    n = len(keys)
    if candidates.ndim != 4 or candidates.shape[0] != n or candidates.shape[2:] != (HORIZON_WAYPOINTS, 3):
        raise ValueError(f"candidates must be ({n}, K, {HORIZON_WAYPOINTS}, 3), got {candidates.shape}")
    if scores.shape != candidates.shape[:2]:
        raise ValueError(f"scores must be {candidates.shape[:2]}, got {scores.shape}")
    if not np.isfinite(scores).all():
        raise ValueError("scores must be finite")
    k = candidates.shape[1]
    table = pa.table(
        {
            "sample_key": pa.array(list(keys), pa.string()),
            "candidates": pa.ListArray.from_arrays(np.arange(n + 1, dtype=np.int32) * k * _VALUES, candidates.ravel()),
            "scores": pa.ListArray.from_arrays(np.arange(n + 1, dtype=np.int32) * k, scores.ravel()),
        }
    ).cast(PREDICTIONS)
    write_parquet_atomic(table, Path(path))


@dataclass(frozen=True)
class PredictionRows:
    """The rows of a predictions file for the asked keys, in their order (arrow memory, float32),
    all with ``k`` candidates; :meth:`block` widens a run of them to numpy float64."""

    table: pa.Table
    k: int

    def block(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """(candidates (n, K, 20, 3), scores (n, K)) float64 of rows start..stop-1."""
        rows = self.table.slice(start, stop - start)
        n = rows.num_rows
        candidates = rows.column("candidates").combine_chunks().flatten().to_numpy().astype(np.float64)
        scores = rows.column("scores").combine_chunks().flatten().to_numpy().astype(np.float64)
        return candidates.reshape(n, self.k, HORIZON_WAYPOINTS, 3), scores.reshape(n, self.k)


def read_predictions(path: str | Path, keys: Sequence[str]) -> PredictionRows:
    """The rows of the samples ``keys`` in their order. Raises :class:`PredictionsError` naming the
    file: unreadable, columns missing or of other types, nulls, rows of different K or wrong
    lengths, a key twice, keys without a row (how many, and one of them), non-finite scores."""
    try:
        table = pq.read_table(path)
        table = table.select(PREDICTIONS.names).cast(PREDICTIONS)
    except (OSError, KeyError, pa.ArrowException) as exc:
        raise PredictionsError(f"{path}: not a predictions file (schemas.tables.PREDICTIONS): {exc}") from exc
    for name in PREDICTIONS.names:
        if table.column(name).null_count:
            raise PredictionsError(f"{path}: column {name!r} holds nulls")
    ks = np.unique(pc.list_value_length(table.column("scores")).to_numpy())
    if len(ks) != 1 or ks[0] < 1:
        raise PredictionsError(f"{path}: every row needs the same K >= 1 scores, found K in {sorted(ks.tolist())}")
    k = int(ks[0])
    if (pc.list_value_length(table.column("candidates")).to_numpy() != k * _VALUES).any():
        raise PredictionsError(f"{path}: candidates must hold K*{HORIZON_WAYPOINTS}*3 = {k * _VALUES} values per row")
    file_keys = table.column("sample_key").to_pylist()
    row = {key: i for i, key in enumerate(file_keys)}
    if len(row) != len(file_keys):
        raise PredictionsError(f"{path}: {len(file_keys) - len(row)} sample keys appear more than once")
    missing = [key for key in keys if key not in row]
    if missing:
        raise PredictionsError(
            f"{path}: {len(missing)} of {len(keys)} samples have no prediction (e.g. {missing[0]!r})"
        )
    picked = table.take(pa.array([row[key] for key in keys], pa.int64()))
    if not np.isfinite(picked.column("scores").combine_chunks().flatten().to_numpy()).all():
        raise PredictionsError(f"{path}: scores must be finite")
    return PredictionRows(picked, k)
