"""The pipeline's stages as DAG task functions: each wraps one stage's library function, writes
its outputs atomically under the build root and returns a :class:`TaskOutput`.

Signature of every task function: ``fn(root: Path, *args, upstream: list[TaskResult], **params)``.
Per-source functions get a :class:`SourceRef`; reductions read what their upstream produced.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dags.tasks import Artefact, TaskOutput, TaskResult
from pipeline.atomic import write_parquet_atomic
from pipeline.ingest.run import merge_tables
from pipeline.ingest.stage import SourceRef, SplitConfig, ingest_log, sha256_of
from pipeline.timeline import TimelineConfig
from schemas.registry import load_datasets, load_embodiments
from schemas.tables import QUARANTINE
from schemas.validate import conform

def source_slug(ref: SourceRef) -> str:
    return hashlib.sha256(f"{ref.dataset}\0{ref.source}".encode()).hexdigest()[:16]


def source_fingerprint(ref: SourceRef) -> str:
    """Content hash of everything a source's tasks read: the log and its calibration."""
    h = hashlib.sha256(f"{ref.dataset}\0{ref.source}\0{ref.robot_instance}\0".encode())
    h.update(sha256_of(ref.path).encode() if ref.path.exists() else b"missing")
    if ref.calibration is not None and ref.calibration.is_file():
        h.update(sha256_of(ref.calibration).encode())
    return h.hexdigest()


def ingest_task(root: Path, ref: SourceRef, *, upstream: list[TaskResult], timeline: dict | None = None,
                split: dict | None = None) -> TaskOutput:
    result = ingest_log(ref, load_datasets(), load_embodiments(), TimelineConfig(**(timeline or {})),
                        SplitConfig(**(split or {})))
    arts = []
    for ep_id, table in sorted(result.timelines.items()):
        rel = f"timeline/{ep_id}.parquet"
        write_parquet_atomic(table, root / rel)
        arts.append(Artefact(rel, "timeline", table.num_rows))
    part = f"ingest/{source_slug(ref)}"
    write_parquet_atomic(result.episodes, root / part / "episodes.parquet")
    write_parquet_atomic(result.quarantine, root / part / "quarantine.parquet")
    arts += [Artefact(f"{part}/episodes.parquet", "episodes", result.episodes.num_rows),
             Artefact(f"{part}/quarantine.parquet", "quarantine", result.quarantine.num_rows)]
    return TaskOutput(arts, {"summary": result.summary, "episodes": f"{part}/episodes.parquet",
                             "quarantine": f"{part}/quarantine.parquet"})


def failed_task_rows(upstream: list[TaskResult]) -> list[dict]:
    """Quarantine rows for upstream tasks that failed, so a crash is never silent."""
    return [{"source": r.label, "stage": r.stage, "reason": "task_failed", "detail": f"{r.label}: {r.error}",
             "episode_id": None, "t_start_ns": None, "t_end_ns": None} for r in upstream if not r.ok]


def merge_ingest_task(root: Path, *, upstream: list[TaskResult]) -> TaskOutput:
    ok = [r for r in upstream if r.ok]
    episodes = merge_tables([pq.read_table(root / r.payload["episodes"]) for r in ok], "episodes")
    parts = [pq.read_table(root / r.payload["quarantine"]) for r in ok]
    failed = failed_task_rows(upstream)
    if failed:
        parts.append(conform(pa.Table.from_pylist(failed, schema=QUARANTINE), "quarantine"))
    quarantine = merge_tables(parts, "quarantine")
    write_parquet_atomic(episodes, root / "episodes.parquet")
    write_parquet_atomic(quarantine, root / "quarantine.parquet")
    return TaskOutput([Artefact("episodes.parquet", "episodes", episodes.num_rows),
                       Artefact("quarantine.parquet", "quarantine", quarantine.num_rows)],
                      {"summaries": [r.payload["summary"] for r in ok], "failed": len(failed)})
