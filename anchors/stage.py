"""Anchors stage: the build's normalised samples -> K anchors and every sample's nearest anchor.

Reads ``samples/<episode_id>.parquet`` of the given episodes of each split (schemas: samples;
paths in :mod:`fleetdata.schemas.layout`), fits constrained K-means on the samples of the fitted
splits only (:data:`fleetdata.schemas.tables.FITTED_SPLITS`: train; val, eval and test never
shape an anchor), evaluates the fit per split (in-sample for train, held out for the others) and
writes under the build root: the anchor files of :mod:`fleetdata.anchors.io` in ``anchors/`` and
``anchors/assignment.parquet`` (episode_id, tick, anchor_id: the nearest anchor of every sample of
every split, the id the shards carry) and ``anchors/usage.parquet`` (dataset_id, split, anchor_id,
count: samples per nearest anchor, what the report draws without reading every sample). No
train samples: nothing is written and
:func:`run_anchors` returns None.

Memory is bounded by the samples' numbers, not by Python objects: :func:`read_samples` counts the
rows from the parquet footers, preallocates float32 arrays and streams one file (in record
batches) at a time into them; the fit and the metrics convert to float64 one block at a time
(float32 -> float64 is exact, so the results equal a fit on a float64 copy bitwise).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.schemas import layout
from fleetdata.schemas.atomic import write_parquet_atomic
from fleetdata.schemas.registry import Registry
from fleetdata.schemas.tables import FITTED_SPLITS, HORIZON_WAYPOINTS, SPLITS, fitted_record

from .io import FORMAT_VERSION, trajectory_hash, write_anchors
from .kmeans import DEFAULT_K, fit_constrained_kmeans
from .metrics import evaluate_anchors

# What the stage writes for the same samples changes with the anchor files' format.
STAGE_VERSION = str(FORMAT_VERSION)

_COLUMNS = ["episode_id", "tick", "dataset_id", "traj_norm", "scale_m"]
READ_BATCH_ROWS = 65_536  # rows per record batch read from a sample file


@dataclass(frozen=True)
class AnchorsResult:
    written: list[tuple[str, str, int | None]]  # (path relative to the build root, kind, rows)
    anchors_sha256: str  # of anchors/anchors.npy: what the anchors' readers are keyed by
    scales_m: dict[str, float]  # dataset name -> the scale its samples were normalised with
    k: int
    fitted_on: dict  # splits, episodes and samples the fit saw (for the manifest)


@dataclass(frozen=True)
class Samples:
    """The columns of N samples the stage needs, rows in file order then file row order.

    traj (N, T, 3) float32: traj_norm (normalised units); scale_m (N,) float32: metres per
    normalised xy unit; dataset_id (N,) int16; episode_id (string) and tick (int32): arrow
    chunked arrays (N,), the assignment's key columns, kept in arrow memory.
    """

    traj: np.ndarray
    scale_m: np.ndarray
    dataset_id: np.ndarray
    episode_id: pa.ChunkedArray
    tick: pa.ChunkedArray


def count_rows(files: Sequence[Path]) -> list[int]:
    """Rows of each parquet file, from its footer (no data is read)."""
    return [pq.ParquetFile(f).metadata.num_rows for f in files]


def read_samples(
    files: Sequence[Path], horizon: int = HORIZON_WAYPOINTS, counts: Sequence[int] | None = None
) -> Samples:
    """Stream the sample files into preallocated arrays (see :class:`Samples`); ``counts``: their
    footers' row counts when the caller has read them already (:func:`count_rows`).

    One record batch of one file is in memory besides the outputs. Raises ValueError when a
    file holds other rows than its footer says (it changed while being read).
    """
    counts = count_rows(files) if counts is None else counts
    n = sum(counts)
    traj = np.empty((n, horizon, 3), dtype=np.float32)
    scale = np.empty(n, dtype=np.float32)
    dataset_id = np.empty(n, dtype=np.int16)
    episode_id: list[pa.Array] = []
    tick: list[pa.Array] = []
    at = 0
    for f, count in zip(files, counts):
        start = at
        for batch in pq.ParquetFile(f).iter_batches(batch_size=READ_BATCH_ROWS, columns=_COLUMNS):
            m = batch.num_rows
            if at + m > start + count:
                raise ValueError(f"{f}: more rows than its footer's {count}")
            flat = batch.column("traj_norm").flatten().to_numpy()
            traj[at : at + m] = flat.reshape(m, horizon, 3)
            scale[at : at + m] = batch.column("scale_m").to_numpy()
            dataset_id[at : at + m] = batch.column("dataset_id").to_numpy()
            episode_id.append(batch.column("episode_id"))
            tick.append(batch.column("tick"))
            at += m
        if at != start + count:
            raise ValueError(f"{f}: {at - start} rows, its footer says {count}")
    return Samples(
        traj=traj,
        scale_m=scale,
        dataset_id=dataset_id,
        episode_id=pa.chunked_array(episode_id, type=pa.string()),
        tick=pa.chunked_array(tick, type=pa.int32()),
    )


def _scales_m(samples: Samples, registry: Registry) -> dict[str, float]:
    """Dataset name -> the scale of its first sample (one scale per dataset), as float64."""
    names = {d.id: d.name for d in registry.datasets.values()}
    ids = samples.dataset_id
    uniq, first = np.unique(ids, return_index=True)
    return {names[int(i)]: float(samples.scale_m[j]) for i, j in zip(uniq, first)}


def anchor_usage(
    dataset_id: np.ndarray, nearest: np.ndarray, split_rows: Sequence[tuple[str, int]], k: int
) -> pa.Table:
    """Samples per (dataset_id, split, anchor_id), non-zero counts only, sorted by split (in
    ``split_rows`` order), dataset and anchor: ``nearest`` and ``dataset_id`` are per sample,
    the samples of each split a consecutive run of its ``split_rows`` length."""
    cols: dict[str, list] = {"dataset_id": [], "split": [], "anchor_id": [], "count": []}
    at = 0
    for split, n in split_rows:
        ds, ids = dataset_id[at : at + n], nearest[at : at + n].astype(np.int64)
        at += n
        for d in np.unique(ds).tolist():
            counts = np.bincount(ids[ds == d], minlength=k)
            used = np.flatnonzero(counts)
            cols["dataset_id"] += [d] * len(used)
            cols["split"] += [split] * len(used)
            cols["anchor_id"] += used.tolist()
            cols["count"] += counts[used].tolist()
    return pa.table(
        {
            "dataset_id": pa.array(cols["dataset_id"], pa.int16()),
            "split": pa.array(cols["split"], pa.string()),
            "anchor_id": pa.array(cols["anchor_id"], pa.int16()),
            "count": pa.array(cols["count"], pa.int64()),
        }
    )


def run_anchors(
    root: Path,
    episodes_by_split: Mapping[str, Sequence[str]],
    registry: Registry,
    *,
    k: int = DEFAULT_K,
    seed: int = 0,
    sample_size: int | None = None,
) -> AnchorsResult | None:
    """Fit (on the fitted splits' samples), evaluate and write the anchors; assign every split's
    samples (module docstring). ``episodes_by_split``: split name -> episode ids."""
    unknown = sorted(set(episodes_by_split) - set(SPLITS))
    if unknown:
        raise ValueError(f"unknown splits {unknown}; splits are {SPLITS}")
    # Fitted splits first, so the fit reads a prefix of the arrays (a view, no copy), then the rest.
    order = [*FITTED_SPLITS, *(s for s in SPLITS if s not in FITTED_SPLITS)]
    files = [(s, root / layout.SAMPLES.format(episode_id=ep)) for s in order for ep in episodes_by_split.get(s, ())]
    file_rows = count_rows([f for _, f in files])  # footers read once, for the split ranges and the reader
    counts = {s: sum(n for (t, _), n in zip(files, file_rows) if t == s) for s in order}
    n_fit = sum(counts[s] for s in FITTED_SPLITS)
    if n_fit == 0:
        return None
    samples = read_samples([f for _, f in files], counts=file_rows)
    traj, scale = samples.traj[:n_fit], samples.scale_m[:n_fit]
    fit = fit_constrained_kmeans(traj, k=min(k, n_fit), seed=seed, sample_size=sample_size)
    evaluation = evaluate_anchors(traj, fit.anchors, fit.labels, scale)
    nearest, by_split = [evaluation.nearest], {"+".join(FITTED_SPLITS): evaluation.metrics}
    at = n_fit
    for s in order[len(FITTED_SPLITS) :]:
        rows = slice(at, at + counts[s])
        if counts[s]:
            held_out = evaluate_anchors(samples.traj[rows], fit.anchors, None, samples.scale_m[rows])
            nearest.append(held_out.nearest)
            by_split[s] = held_out.metrics
        at += counts[s]
    fitted_on = fitted_record(sum(len(episodes_by_split.get(s, ())) for s in FITTED_SPLITS), n_fit)
    scales_m = _scales_m(samples, registry)
    # The hash is of the float64 values, as the anchors.json of earlier builds recorded it.
    data_hash = trajectory_hash(traj, dtype=np.float64)
    written = write_anchors(
        root / layout.ANCHORS_DIR,
        fit,
        scales_m,
        evaluation,
        data_hash=data_hash,
        metrics_by_split=by_split,
        fitted_on=fitted_on,
    )
    nearest_ids = np.concatenate(nearest).astype(np.int16)
    assignment = pa.table({"episode_id": samples.episode_id, "tick": samples.tick, "anchor_id": pa.array(nearest_ids)})
    write_parquet_atomic(assignment, root / layout.ANCHOR_ASSIGNMENT)
    usage = anchor_usage(samples.dataset_id, nearest_ids, [(s, counts[s]) for s in order], int(fit.anchors.shape[0]))
    write_parquet_atomic(usage, root / layout.ANCHOR_USAGE)
    files_written = [(f"{layout.ANCHORS_DIR}/{p.name}", p.suffix.lstrip("."), None) for p in written.values()]
    files_written.append((layout.ANCHOR_ASSIGNMENT, "anchor_assignment", assignment.num_rows))
    files_written.append((layout.ANCHOR_USAGE, "anchor_usage", usage.num_rows))
    digest = hashlib.sha256((root / layout.ANCHORS).read_bytes()).hexdigest()
    return AnchorsResult(files_written, digest, scales_m, int(fit.anchors.shape[0]), fitted_on)
