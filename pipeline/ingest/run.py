"""``fleetdata ingest``: many sources into one output folder, one source at a time (the build DAG
schedules the same per-source functions of :mod:`fleetdata.pipeline.ingest.stage` as parallel tasks).

Writes under ``out_dir`` (:mod:`fleetdata.schemas.layout`): each episode's timeline, then ``episodes.parquet``
and ``quarantine.parquet`` merged over all sources in source order. All writes are atomic.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from fleetdata.pipeline.ingest.stage import (
    IngestResult,
    SplitConfig,
    ingest_log,
    merge_tables,
    write_ingest_result,
)
from fleetdata.pipeline.ingest.timeline import TimelineConfig
from fleetdata.schemas import layout
from fleetdata.schemas.registry import DatasetDef, Embodiment
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.atomic import write_parquet_atomic


def ingest_sources(
    refs: Sequence[SourceRef],
    datasets: dict[str, DatasetDef],
    embodiments: dict[str, Embodiment],
    out_dir: Path,
    timeline_cfg: TimelineConfig = TimelineConfig(),
    split_cfg: SplitConfig = SplitConfig(),
    progress: bool = True,
) -> list[dict]:
    """Ingest each source, write timelines, then the merged episodes and quarantine tables."""
    results: list[IngestResult] = []
    # disable=None: tqdm's own rule, no bar when stderr is not a terminal (a log file, a pipe).
    for ref in tqdm(refs, desc="ingest", unit="log", disable=None if progress else True):
        result = ingest_log(ref, datasets, embodiments, timeline_cfg, split_cfg)
        write_ingest_result(result, out_dir)
        results.append(result)
    write_parquet_atomic(merge_tables([r.episodes for r in results], "episodes"), out_dir / layout.EPISODES)
    write_parquet_atomic(merge_tables([r.quarantine for r in results], "quarantine"), out_dir / layout.QUARANTINE)
    return [r.summary for r in results]


def format_summary(summaries: Sequence[dict]) -> str:
    """Per-dataset table: logs, episodes, hours, ticks, quarantine rows."""
    per: dict[str, dict] = {}
    for s in summaries:
        d = per.setdefault(
            s.get("dataset", "?"), {"logs": 0, "episodes": 0, "hours": 0.0, "ticks": 0, "quarantined": 0}
        )
        d["logs"] += 1
        for k in ("episodes", "hours", "ticks", "quarantined"):
            d[k] += s.get(k, 0)
    lines = [f"{'dataset':14s} {'logs':>5s} {'episodes':>8s} {'hours':>8s} {'ticks':>8s} {'quarantined':>11s}"]
    for name, d in sorted(per.items()):
        lines.append(
            f"{name:14s} {d['logs']:5d} {d['episodes']:8d} {d['hours']:8.3f} {d['ticks']:8d} {d['quarantined']:11d}"
        )
    return "\n".join(lines)
