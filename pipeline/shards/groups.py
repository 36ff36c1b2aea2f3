"""The build's shards, written per shard group and merged into one index per split.

A build's sources fall into ``groups`` shard groups (:func:`fleetdata.schemas.layout.shard_group`:
a hash of the source, so a source's group does not depend on the other sources). One task per
group, :func:`run_shard_group`, writes every split's shards of that group's episodes
(:func:`fleetdata.pipeline.shards.stage.write_shards` with the group's name: files
``<fmt>/<split>/part-GGGGG-NNNNNN.parquet`` / ``shard-GGGGG-NNNNNN.tar``), the group's index of
each split (``layout.SHARD_GROUP_INDEX``) and the targets it left out as quarantine rows
(``layout.SHARD_GROUP_QUARANTINE``). The groups run in parallel, and each reads only its own
episodes' frames and samples. :func:`merge_shard_indexes` then writes each split's
``layout.SHARD_INDEX``: the groups' shard lists concatenated in group order, so chunk order,
and with it everything a loader derives (rank and worker partitions, resume state), is fixed by
the inputs, not by which group finished first. Adding a log re-writes its group's shards and the
indexes only, unless it changes the anchors (a train log), whose ids every shard carries.

Anchor ids: with anchors (``anchors/anchors.npy``), each target's is its nearest anchor
(:func:`fleetdata.schemas.trajectory.nearest_anchor` over the normalised xy, the clustering's
metric: the id ``anchors/assignment.parquet`` records), computed here from the group's samples,
so a group depends on the anchors' bytes only, not on the other groups' samples.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.pipeline.shards.stage import ShardConfig, write_shards
from fleetdata.schemas import layout
from fleetdata.schemas.problems import Problem, quarantine_rows, quarantine_table
from fleetdata.schemas.shard_format import FORMATS
from fleetdata.schemas.shard_format.writer import index_bytes
from fleetdata.schemas.tables import HORIZON_WAYPOINTS, SPLITS
from fleetdata.schemas.trajectory import nearest_anchor
from fleetdata.storage.atomic import write_bytes_atomic, write_parquet_atomic

DEFAULT_GROUPS = 64  # enough groups to keep 64 workers busy; a parameter, since it names files


@dataclass(frozen=True)
class GroupShards:
    written: list[tuple[str, str, int | None]]  # (path relative to the build root, kind, rows)
    splits: dict[str, dict]  # split -> chunks, samples, excluded targets


def with_nearest_anchors(samples: pa.Table, anchors: np.ndarray) -> pa.Table:
    """``samples`` with ``anchor_id`` set to each sample's nearest anchor (module docstring)."""
    traj = samples.column("traj_norm").combine_chunks().flatten().to_numpy()
    ids = nearest_anchor(traj.reshape(samples.num_rows, HORIZON_WAYPOINTS, 3), anchors)
    field = samples.schema.field("anchor_id")
    return samples.set_column(
        samples.schema.get_field_index("anchor_id"), field, pa.array(ids.astype(np.int16), field.type)
    )


def run_shard_group(
    root: Path,
    group: int,
    episodes: Sequence[tuple[str, str]],
    anchors: np.ndarray | None,
    *,
    chunk_targets: int = ShardConfig.chunk_targets,
    shard_bytes: int = ShardConfig.shard_bytes,
) -> GroupShards:
    """Every split's shards of one group (module docstring) from the build's ``frames/`` and
    ``samples/``: ``episodes`` are (episode id, the source spelling its quarantine rows use);
    ``anchors``: (K, 20, 3) normalised anchors to label the targets with, or None."""
    name = layout.group_name(group)
    source_of = dict(episodes)
    by_split: dict[str, list[pa.Table]] = {}
    for ep in sorted(source_of):  # an episode lies in one split
        table = pq.read_table(root / layout.SAMPLES.format(episode_id=ep))
        if table.num_rows:
            by_split.setdefault(table.column("split")[0].as_py(), []).append(table)
    written: list[tuple[str, str, int | None]] = []
    counts: dict[str, dict] = {}
    rows: list[dict[str, Any]] = []
    for split in SPLITS:
        tables = by_split.get(split, [])
        report = write_shards(
            root / layout.FRAMES_DIR,
            (with_nearest_anchors(t, anchors) for t in tables) if anchors is not None else tables,
            root,
            split,
            chunk_targets=chunk_targets,
            shard_bytes=shard_bytes,
            group=name,
        )
        written += [(s.path, "shard", s.n_samples) for s in report.shards]
        written += [(p, "shard_index", None) for p in report.indexes]
        counts[split] = {"chunks": report.n_chunks, "samples": report.n_samples, "excluded": report.n_excluded}
        for s in report.excluded_spans:
            detail = (
                f"episode {s.episode_id}: {s.n_targets} target(s) at ticks {s.first_tick}..{s.last_tick} "
                f"left out of the {split} shards: {s.why}"
            )
            rows += quarantine_rows(
                source_of[s.episode_id],
                "shards",
                [(s.episode_id, Problem("missing_frame", detail, s.t_start_ns, s.t_end_ns))],
            )
    quarantine = quarantine_table(rows)
    part = layout.SHARD_GROUP_QUARANTINE.format(group=name)
    write_parquet_atomic(quarantine, root / part)
    written.append((part, "quarantine", quarantine.num_rows))
    return GroupShards(written, counts)


def merge_shard_indexes(
    root: Path, groups: Sequence[int], formats: Sequence[str] = FORMATS
) -> list[tuple[str, str, int | None]]:
    """Write every split's ``layout.SHARD_INDEX`` of each format from the groups' indexes
    (``groups`` in any order: they are merged in group order); a split no group has shards of
    gets an empty index, as a build with no such episodes does. Returns what was written."""
    written: list[tuple[str, str, int | None]] = []
    for fmt in formats:
        for split in SPLITS:
            shards: list = []
            for group in sorted(groups):
                part = root / layout.SHARD_GROUP_INDEX.format(group=layout.group_name(group), fmt=fmt, split=split)
                doc = json.loads(part.read_text())
                if doc.get("format") != fmt or doc.get("split") != split:
                    raise ValueError(f"{part}: an index of {doc.get('format')}/{doc.get('split')}, not {fmt}/{split}")
                shards += doc["shards"]
            index = layout.SHARD_INDEX.format(fmt=fmt, split=split)
            write_bytes_atomic(index_bytes(fmt, split, shards), root / index)
            written.append((index, "json", None))
    return written
