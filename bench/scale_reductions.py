"""The build's serial reductions at SideWalks-300 size, on synthetic inputs of realistic size.

``run_reductions(segments=48_508, groups=64) -> dict`` writes, in a temporary folder and untimed,
what the reductions read at that size, then times each reduction's own function on it:

- ``shards_index_merge``: :func:`fleetdata.pipeline.shards.groups.merge_shard_indexes` over
  ``groups`` shard groups' indexes of both formats and every split, holding SideWalks-300's
  chunks: 300 h at 20 Hz is 21.6 M targets, 64 a chunk, 230 chunks (~256 MB) a shard;
- ``quarantine_merge``: :func:`fleetdata.dags.stages.merge_quarantine_task` over one quarantine
  part per segment and per-source stage (ingest, video, labels, preferences) and one per shard
  group, ``QUARANTINED_SHARE`` of the segments with rows in one of them (a few rows each);
- ``report_merge``: the report task over one partial per segment
  (:func:`fleetdata.bench.scale_report.run_report_merge`: merging the partials, then every
  section's tables and plots and the page); its ``seconds`` are those two together.

Per reduction: seconds, inputs and outputs (counts and MB). These are the reductions' own costs,
the same functions a build runs (without the cluster's scheduling, which ``bench scale``'s
builds measure).
"""

from __future__ import annotations

import random
import tempfile
import time
from pathlib import Path
from typing import Any

from fleetdata.bench.scale_report import run_report_merge
from fleetdata.dags.stages import merge_quarantine_task
from fleetdata.dags.tasks import TaskResult
from fleetdata.pipeline.shards.groups import DEFAULT_GROUPS, merge_shard_indexes
from fleetdata.schemas import layout
from fleetdata.schemas.problems import Problem, quarantine_rows, quarantine_table
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.shard_format import FORMATS, shard_name
from fleetdata.schemas.shard_format.writer import index_bytes
from fleetdata.schemas.tables import SPLITS
from fleetdata.storage.atomic import write_bytes_atomic, write_parquet_atomic

HOURS = 300.0
TARGETS = int(HOURS * 3600 * 20)
CHUNK_TARGETS = 64
CHUNKS_PER_SHARD = 230
SPLIT_SHARES = {"train": 0.7, "val": 0.1, "eval": 0.1, "test": 0.1}
PER_SOURCE_STAGES = ("ingest", "video", "labels", "preferences")
QUARANTINED_SHARE = 0.1  # segments with a quarantine row (a bad message, a gap, a dropped frame)
SEED = 0


def _shard(fmt: str, name: str, chunks: int, rng: random.Random) -> dict:
    sizes = [rng.randrange(900_000, 1_300_000) for _ in range(chunks)]
    doc: dict[str, Any] = {
        "name": name,
        "sha256": f"{rng.getrandbits(256):064x}",
        "bytes": sum(sizes) + 1024,
        "n_chunks": chunks,
        "n_samples": chunks * CHUNK_TARGETS,
        "chunks": {
            "n_targets": [CHUNK_TARGETS] * chunks,
            "dataset_id": [rng.randrange(12) for _ in range(chunks)],
            "embodiment_id": [rng.randrange(9) for _ in range(chunks)],
        },
    }
    if fmt == "wds":
        offsets = [sum(sizes[:i]) for i in range(chunks)]
        doc["chunks"] |= {"offset": offsets, "size": sizes, "crc32": [rng.getrandbits(32) for _ in range(chunks)]}
    return doc


def write_group_indexes(root: Path, groups: int) -> int:
    """Every group's index of every format and split; returns the chunks per format."""
    rng = random.Random(SEED)
    total = 0
    for split, share in SPLIT_SHARES.items():
        chunks = int(TARGETS * share / CHUNK_TARGETS / groups)
        total += chunks * groups
        for g in range(groups):
            name = layout.group_name(g)
            for fmt in FORMATS:
                per_shard = [CHUNKS_PER_SHARD] * (chunks // CHUNKS_PER_SHARD) + [chunks % CHUNKS_PER_SHARD]
                shards = [_shard(fmt, shard_name(fmt, i, name), n, rng) for i, n in enumerate(per_shard) if n]
                rel = layout.SHARD_GROUP_INDEX.format(group=name, fmt=fmt, split=split)
                write_bytes_atomic(index_bytes(fmt, split, shards), root / rel)
    return total


def write_quarantine_parts(root: Path, segments: int, groups: int) -> list[TaskResult]:
    """One part per segment and per-source stage plus one per group, as the tasks' results."""
    rng = random.Random(SEED)
    results = []
    for i in range(segments):
        source = f"robot_{i % 281:03d}/seg_{i:06d}.mcap"
        slug = layout.source_slug("fleet", source)
        bad = rng.choice(PER_SOURCE_STAGES) if rng.random() < QUARANTINED_SHARE else None
        for stage in PER_SOURCE_STAGES:
            rel = f"{stage}/{slug}/quarantine.parquet"
            problems = [
                (f"{slug}{k}", Problem("corrupt_frame", f"frame {k}: undecodable", 10**9 * k, 10**9 * k + 5))
                for k in range(rng.randrange(1, 4) if stage == bad else 0)
            ]
            table = quarantine_table(quarantine_rows(source, stage, problems))
            write_parquet_atomic(table, root / rel)
            artefact = {"path": rel, "kind": "quarantine", "rows": table.num_rows, "sha256": ""}
            results.append(
                TaskResult(f"{stage}{i}", stage, f"fleet:{source}", True, True, [artefact], {"quarantine": rel})
            )
    for g in range(groups):
        rel = layout.SHARD_GROUP_QUARANTINE.format(group=layout.group_name(g))
        write_parquet_atomic(quarantine_table([]), root / rel)
        artefact = {"path": rel, "kind": "quarantine", "rows": 0, "sha256": ""}
        results.append(TaskResult(f"g{g}", "shard_groups", f"group {g}", True, True, [artefact], {"quarantine": rel}))
    return results


def _mb(paths) -> float:
    return round(sum(p.stat().st_size for p in paths) / 2**20, 1)


def run_reductions(segments: int, groups: int = DEFAULT_GROUPS) -> dict:
    """Time the reductions at ``segments`` (module docstring); a JSON-ready dict."""
    with tempfile.TemporaryDirectory(prefix="fleetdata-bench-reductions-") as tmp:
        root = Path(tmp)
        chunks = write_group_indexes(root, groups)
        start = time.perf_counter()
        merge_shard_indexes(root, range(groups))
        index_s = time.perf_counter() - start
        index_in = _mb((root / "shards/groups").rglob("*.json"))
        index_out = _mb([root / layout.SHARD_INDEX.format(fmt=f, split=s) for f in FORMATS for s in SPLITS])

        parts = write_quarantine_parts(root, segments, groups)
        start = time.perf_counter()
        out = merge_quarantine_task(root, packaged_registry(), upstream=parts)
        quarantine_s = time.perf_counter() - start
    report = run_report_merge(segments)
    return {
        "report_merge": {"seconds": report["total_s"], **report},
        "shards_index_merge": {
            "seconds": round(index_s, 3),
            "groups": groups,
            "chunks_per_format": chunks,
            "input_mb": index_in,
            "output_mb": index_out,
        },
        "quarantine_merge": {
            "seconds": round(quarantine_s, 3),
            "parts": len(parts),
            "parts_with_rows": sum(r.artefacts[0]["rows"] > 0 for r in parts),
            "rows": out.payload["rows"],
        },
    }
