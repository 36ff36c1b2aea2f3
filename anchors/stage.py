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

On a cluster (the stage runs as a task on a dask worker of a cluster with several workers on
one host, as a build's LocalCluster): each block of 65,536 rows is read from its sample files by
a worker and stays there, the fit's and the evaluation's passes run as tasks per block
(:func:`fleetdata.anchors.kmeans.fit_constrained_kmeans_cluster`), and this process reads only the
per-sample keys (episode, tick, dataset, scale); the files written are byte-identical to the
in-process path's, which runs everywhere else.

Memory is bounded by the samples' numbers, not by Python objects: :func:`read_samples` counts the
rows from the parquet footers, preallocates float32 arrays and streams one file (in record
batches) at a time into them; the fit and the metrics convert to float64 one block at a time
(float32 -> float64 is exact, so the results equal a fit on a float64 copy bitwise).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.schemas import layout
from fleetdata.schemas.registry import Registry
from fleetdata.schemas.tables import FITTED_SPLITS, HORIZON_WAYPOINTS, SPLITS, fitted_record
from fleetdata.storage.atomic import write_parquet_atomic

from .blocks import DEFAULT_CHUNK_SIZE, ClusterBlocks
from .io import FORMAT_VERSION, HASH_ROWS, block_digest, hash_of_digests, trajectory_hash, write_anchors
from .kmeans import DEFAULT_K, fit_constrained_kmeans, fit_constrained_kmeans_cluster
from .metrics import evaluate_anchors, evaluate_blocks

# The cluster path hashes the samples per block: its blocks must be the hash's.
assert DEFAULT_CHUNK_SIZE == HASH_ROWS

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

    traj (N, T, 3) float32: traj_norm (normalised units), or None when not read; scale_m (N,) float32: metres per
    normalised xy unit; dataset_id (N,) int16; episode_id (string) and tick (int32): arrow
    chunked arrays (N,), the assignment's key columns, kept in arrow memory.
    """

    traj: np.ndarray | None
    scale_m: np.ndarray
    dataset_id: np.ndarray
    episode_id: pa.ChunkedArray
    tick: pa.ChunkedArray


def count_rows(files: Sequence[Path]) -> list[int]:
    """Rows of each parquet file, from its footer (no data is read)."""
    return [pq.ParquetFile(f).metadata.num_rows for f in files]


def read_samples(
    files: Sequence[Path],
    horizon: int = HORIZON_WAYPOINTS,
    counts: Sequence[int] | None = None,
    with_traj: bool = True,
) -> Samples:
    """Stream the sample files into preallocated arrays (see :class:`Samples`); ``counts``: their
    footers' row counts when the caller has read them already (:func:`count_rows`); with_traj
    False: every column but the trajectories (traj is then None: the cluster's workers read them).

    One record batch of one file is in memory besides the outputs. Raises ValueError when a
    file holds other rows than its footer says (it changed while being read).
    """
    counts = count_rows(files) if counts is None else counts
    n = sum(counts)
    traj = np.empty((n, horizon, 3), dtype=np.float32) if with_traj else None
    columns = _COLUMNS if with_traj else [c for c in _COLUMNS if c != "traj_norm"]
    scale = np.empty(n, dtype=np.float32)
    dataset_id = np.empty(n, dtype=np.int16)
    episode_id: list[pa.Array] = []
    tick: list[pa.Array] = []
    at = 0
    for f, count in zip(files, counts):
        start = at
        for batch in pq.ParquetFile(f).iter_batches(batch_size=READ_BATCH_ROWS, columns=columns):
            m = batch.num_rows
            if at + m > start + count:
                raise ValueError(f"{f}: more rows than its footer's {count}")
            if traj is not None:
                traj[at : at + m] = batch.column("traj_norm").flatten().to_numpy().reshape(m, horizon, 3)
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
    paths = [f for _, f in files]
    spans = [(s, counts[s]) for s in order[len(FITTED_SPLITS) :]]
    with cluster_client() as client:
        if client is None:
            samples = read_samples(paths, counts=file_rows)
            fit, evaluation, held_out, data_hash = _fit_here(samples, n_fit, spans, k, seed, sample_size)
        else:
            samples = read_samples(paths, counts=file_rows, with_traj=False)
            fit, evaluation, held_out, data_hash = _fit_on_cluster(
                client, paths, file_rows, samples.scale_m, n_fit, spans, k, seed, sample_size
            )
    nearest, by_split = [evaluation.nearest], {"+".join(FITTED_SPLITS): evaluation.metrics}
    for split, ev in held_out.items():
        nearest.append(ev.nearest)
        by_split[split] = ev.metrics
    fitted_on = fitted_record(sum(len(episodes_by_split.get(s, ())) for s in FITTED_SPLITS), n_fit)
    scales_m = _scales_m(samples, registry)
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
    files_written: list[tuple[str, str, int | None]] = [
        (f"{layout.ANCHORS_DIR}/{p.name}", p.suffix.lstrip("."), None) for p in written.values()
    ]
    files_written.append((layout.ANCHOR_ASSIGNMENT, "anchor_assignment", assignment.num_rows))
    files_written.append((layout.ANCHOR_USAGE, "anchor_usage", usage.num_rows))
    digest = hashlib.sha256((root / layout.ANCHORS).read_bytes()).hexdigest()
    return AnchorsResult(files_written, digest, scales_m, int(fit.anchors.shape[0]), fitted_on)


@contextmanager
def cluster_client() -> Iterator[Any]:
    """A client of the dask.distributed cluster this runs on, when it runs as a task on a
    worker of a cluster with several workers, all on this host (the sample files are read by
    path there); None otherwise (then everything runs in this process). The task secedes
    from its worker's thread pool while it waits, so its own worker runs block tasks too."""
    try:
        from distributed import get_worker, worker_client

        worker = get_worker()
    except (ImportError, ValueError):
        yield None
        return
    with worker_client() as client:
        hosts = {w["host"] for w in client.scheduler_info(n_workers=-1)["workers"].values()}
        if len(client.nthreads()) < 2 or hosts != {worker.ip}:
            yield None
        else:
            yield client


def _fit_here(
    samples: Samples, n_fit: int, spans: list[tuple[str, int]], k: int, seed: int, sample_size: int | None
) -> tuple:
    """Fit, in-sample evaluation, held-out evaluations (split -> evaluation) and the data
    hash, in this process."""
    assert samples.traj is not None  # read with its trajectories (read_samples' default)
    traj, scale = samples.traj[:n_fit], samples.scale_m[:n_fit]
    fit = fit_constrained_kmeans(traj, k=min(k, n_fit), seed=seed, sample_size=sample_size)
    evaluation = evaluate_anchors(traj, fit.anchors, fit.labels, scale)
    held_out, at = {}, n_fit
    for split, n in spans:
        if n:
            rows = slice(at, at + n)
            held_out[split] = evaluate_anchors(samples.traj[rows], fit.anchors, None, samples.scale_m[rows])
        at += n
    # The hash is of the float64 values, as the anchors.json of earlier builds recorded it.
    return fit, evaluation, held_out, trajectory_hash(traj, dtype=np.float64)


def read_rows(pieces: Sequence[tuple[str, int, int, int]], horizon: int = HORIZON_WAYPOINTS) -> np.ndarray:
    """(n, 3T) float32 trajectory rows of (file, its rows, first, stop) pieces, in order: one
    block of the cluster path, read by the worker that keeps it. Raises ValueError when a file
    holds other rows than expected (it changed since its footer was read)."""
    out = np.empty((sum(b - a for _, _, a, b in pieces), 3 * horizon), dtype=np.float32)
    at = 0
    for f, count, a, b in pieces:
        parts = [
            batch.column("traj_norm").flatten().to_numpy().reshape(batch.num_rows, 3 * horizon)
            for batch in pq.ParquetFile(f).iter_batches(batch_size=READ_BATCH_ROWS, columns=["traj_norm"])
        ]
        rows = np.concatenate(parts) if parts else np.zeros((0, 3 * horizon), np.float32)
        if rows.shape[0] != count:
            raise ValueError(f"{f}: {rows.shape[0]} rows, its footer says {count}")
        out[at : at + b - a] = rows[a:b]
        at += b - a
    return out


def block_pieces(file_rows: Sequence[int], start: int, stop: int, chunk: int) -> list[list[tuple[int, int, int]]]:
    """Rows [start, stop) of the files' concatenation in blocks of ``chunk`` rows: per block,
    its (file index, first row, stop row) pieces."""
    bounds = np.concatenate([[0], np.cumsum(file_rows)])
    blocks = []
    for a in range(start, stop, chunk):
        b = min(a + chunk, stop)
        first = int(np.searchsorted(bounds, a, side="right")) - 1
        pieces = []
        for i in range(first, len(file_rows)):
            lo, hi = max(a, int(bounds[i])), min(b, int(bounds[i + 1]))
            if lo >= b:
                break
            if hi > lo:
                pieces.append((i, lo - int(bounds[i]), hi - int(bounds[i])))
        blocks.append(pieces)
    return blocks


def _fit_on_cluster(
    client: Any,
    paths: list[Path],
    file_rows: list[int],
    scale_m: np.ndarray,
    n_fit: int,
    spans: list[tuple[str, int]],
    k: int,
    seed: int,
    sample_size: int | None,
) -> tuple:
    """``_fit_here`` with every pass over the rows on the cluster: each block of
    DEFAULT_CHUNK_SIZE rows (the blocks the in-process fit uses, so the bits are the same) is
    read by a worker and stays there; this process holds only the per-sample keys."""
    if not (scale_m > 0).all():
        raise ValueError("scale_m must be positive metres per normalised unit")

    def blocks(start: int, stop: int) -> tuple[ClusterBlocks, list]:
        layout_ = block_pieces(file_rows, start, stop, DEFAULT_CHUNK_SIZE)
        jobs = [[(str(paths[i]), file_rows[i], a, b) for i, a, b in pcs] for pcs in layout_]
        futs = client.map(read_rows, jobs, pure=False)
        sizes = [sum(b - a for _, _, a, b in j) for j in jobs]
        cuts = np.concatenate([[start], start + np.cumsum(sizes)])
        scales = [(scale_m[cuts[i] : cuts[i + 1]],) for i in range(len(sizes))]
        return ClusterBlocks(client, futs, sizes), scales

    fit_rows, fit_scales = blocks(0, n_fit)
    fit = fit_constrained_kmeans_cluster(
        client,
        fit_rows.futures,
        np.diff(fit_rows.offsets).tolist(),
        HORIZON_WAYPOINTS,
        k=min(k, n_fit),
        seed=seed,
        sample_size=sample_size,
    )
    evaluation = evaluate_blocks(fit_rows, fit_scales, fit.anchors, fit.labels)
    digests = fit_rows.pull(block_digest, fit_rows.futures, np.float64)  # blocks of HASH_ROWS rows
    data_hash = hash_of_digests(np.float64, (n_fit, HORIZON_WAYPOINTS, 3), digests)
    held_out, at = {}, n_fit
    for split, n in spans:
        if n:
            rows, scales = blocks(at, at + n)
            held_out[split] = evaluate_blocks(rows, scales, fit.anchors, None)
        at += n
    return fit, evaluation, held_out, data_hash
