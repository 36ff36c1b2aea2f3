"""The pipeline's stages as DAG task functions, wiring only: each reads its upstream payloads,
calls one stage's library function, which writes its outputs atomically under the build root (at
the paths of :mod:`fleetdata.schemas.layout`), and returns a :class:`TaskOutput` naming them.

Signature of every task function: ``fn(root: Path, *args, upstream: list[TaskResult], **params)``.
Per-source functions get ``(ref: SourceRef, registry: Registry)``, reductions ``(registry,)``: the
build's registry (packaged plus the spec's entries). It is not part of task keys: a per-source
task's fingerprint holds its own dataset's and embodiment's entries, so editing one entry re-runs
only that dataset's tasks and the reductions over them.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.dags.anchors_task import labelled_entries
from fleetdata.dags.tasks import Artefact, TaskOutput, TaskResult
from fleetdata.pipeline.ingest.stage import SplitConfig, ingest_log, merge_tables, write_ingest_result
from fleetdata.pipeline.ingest.timeline import TimelineConfig
from fleetdata.pipeline.labels.stage import LabelConfig, label_episode
from fleetdata.pipeline.normalize import (
    compute_scales,
    horizon_reach_m,
    merge_stats,
    normalize_samples,
    partial_from_json,
    partial_to_json,
    read_normalization_json,
    write_normalization_json,
    write_samples,
)
from fleetdata.pipeline.preferences.stage import PreferenceConfig, extract_preferences, write_preferences
from fleetdata.pipeline.report.partials import write_source_partial
from fleetdata.pipeline.report.stage import build_report
from fleetdata.pipeline.shards.groups import DEFAULT_GROUPS, merge_shard_indexes, run_shard_group
from fleetdata.pipeline.video.stage import VideoConfig, undistort_log
from fleetdata.pipeline.video.undistort import MapCache
from fleetdata.schemas import layout
from fleetdata.schemas.problems import quarantine_rows, quarantine_table
from fleetdata.schemas.registry import Registry
from fleetdata.schemas.sources import SourceRef
from fleetdata.schemas.tables import FITTED_SPLITS, fitted_record
from fleetdata.schemas.view import views_document
from fleetdata.storage.atomic import write_json_atomic, write_parquet_atomic

READ_THREADS = 8  # files read at once by a reduction (I/O-bound on object stores and cold disks)


def ingest_task(
    root: Path,
    ref: SourceRef,
    registry: Registry,
    *,
    upstream: list[TaskResult],
    timeline: dict | None = None,
    split: dict | None = None,
) -> TaskOutput:
    """One source's timelines and its episodes and quarantine parts (merged by the reductions)."""
    result = ingest_log(
        ref, registry.datasets, registry.embodiments, TimelineConfig(**(timeline or {})), SplitConfig(**(split or {}))
    )
    slug = layout.source_slug(ref.dataset, ref.source)
    arts = [Artefact(*w) for w in write_ingest_result(result, root, slug)]
    return TaskOutput(
        arts,
        {
            "summary": result.summary,
            "episodes_table": layout.INGEST_EPISODES.format(source=slug),
            "quarantine": layout.INGEST_QUARANTINE.format(source=slug),
        },
    )


def _timeline(root: Path, episode_id: str) -> pa.Table:
    return pq.read_table(root / layout.TIMELINE.format(episode_id=episode_id))


def task_source(label: str, datasets: Collection[str]) -> str:
    """The source a task's label names: a per-source task's label is ``dataset:source``
    (dags.graph), and its rows spell the source as every stage does; a reduction's label as it is."""
    return next((label[len(d) + 1 :] for d in datasets if label.startswith(f"{d}:")), label)


def failed_task_rows(upstream: list[TaskResult], datasets: Collection[str] = ()) -> list[dict]:
    """Quarantine rows for upstream tasks that failed, so a crash is never silent (``datasets``:
    the build's dataset names, to name a per-source task's source as :func:`task_source`)."""
    return [
        {
            "source": task_source(r.label, datasets),
            "stage": r.stage,
            "reason": "task_failed",
            "detail": f"{r.label}: {r.error}",
            "episode_id": None,
            "t_start_ns": None,
            "t_end_ns": None,
        }
        for r in upstream
        if not r.ok
    ]


def _read_tables(root: Path, rels: list[str]) -> list[pa.Table]:
    """The Parquet files ``rels`` (under ``root``), in that order, read on a few threads: a
    reduction over 48,508 segments reads that many small files, and pyarrow reads without the GIL."""
    with ThreadPoolExecutor(READ_THREADS) as pool:
        return list(pool.map(lambda rel: pq.read_table(root / rel), rels))


def _rows(result: TaskResult, rel: str) -> int | None:
    """The rows a task recorded for its artefact ``rel`` (None: not recorded)."""
    return next((a.get("rows") for a in result.artefacts if a["path"] == rel), None)


def merge_episodes_task(root: Path, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """``episodes.parquet``: every source's episodes, in source order."""
    ok = [r for r in upstream if r.ok]
    episodes = merge_tables(_read_tables(root, [r.payload["episodes_table"] for r in ok]), "episodes")
    write_parquet_atomic(episodes, root / layout.EPISODES)
    return TaskOutput(
        [Artefact(layout.EPISODES, "episodes", episodes.num_rows)], {"summaries": [r.payload["summary"] for r in ok]}
    )


def merge_quarantine_task(root: Path, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """``quarantine.parquet``: every stage's quarantine rows plus one per failed task; parts their
    tasks recorded as empty are not read (most are: one per source and stage)."""
    written = [(r, r.payload.get("quarantine")) for r in upstream if r.ok]
    parts = _read_tables(root, [rel for r, rel in written if rel and _rows(r, rel) != 0])
    failed = failed_task_rows(upstream, registry.datasets)
    if failed:
        parts.append(quarantine_table(failed))
    quarantine = merge_tables(parts, "quarantine")
    write_parquet_atomic(quarantine, root / layout.QUARANTINE)
    return TaskOutput(
        [Artefact(layout.QUARANTINE, "quarantine", quarantine.num_rows)],
        {"rows": quarantine.num_rows, "failed": len(failed)},
    )


def video_task(
    root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult], video: dict | None = None
) -> TaskOutput:
    """``frames/<episode_id>.parquet``: each episode's ticks undistorted to 352x128 JPEG, the log
    decoded once for all its episodes; undecodable spans become quarantine rows;
    ``video/<source>/views.json``: each episode's view geometry (what the report projects with)."""
    ingest = upstream[0].payload
    rows = pq.read_table(root / ingest["episodes_table"]).to_pylist()
    episodes = [(r["episode_id"], _timeline(root, r["episode_id"])) for r in rows]
    ds = registry.datasets[ref.dataset]
    if ref.camera is not None:  # the spec placed this source's camera (sources[i].camera)
        ds = replace(ds, camera=ref.camera)
    cfg = VideoConfig(**(video or {}))
    result = undistort_log(
        ref.path,
        ds,
        episodes,
        ref.calibration,
        None,
        root,
        jpeg_quality=cfg.jpeg_quality,
        cache=MapCache(),
        source=ref.source,
        min_coverage=cfg.min_view_coverage,
    )
    part = layout.VIDEO_QUARANTINE.format(source=layout.source_slug(ref.dataset, ref.source))
    write_parquet_atomic(result.quarantine, root / part)
    views = layout.VIDEO_VIEWS.format(source=layout.source_slug(ref.dataset, ref.source))
    write_json_atomic(views_document(result.views), root / views)
    arts = [Artefact(layout.FRAMES.format(episode_id=ep), "frames", n) for ep, n in sorted(result.frames.items())]
    arts.append(Artefact(part, "quarantine", result.quarantine.num_rows))
    arts.append(Artefact(views, "json"))
    return TaskOutput(
        arts,
        {
            "episodes_table": ingest["episodes_table"],
            "quarantine": part,
            "view_id": result.view_id,
            "views": views,
            "summary": result.summary,
        },
    )


def labels_task(
    root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult], labels: dict | None = None
) -> TaskOutput:
    """Raw labels and a stats partial per episode of the source: ``labels/<episode_id>.parquet``
    (samples without the normalised fields) and ``labels/<episode_id>.stats.json``, and the
    episodes' label problems (``gps_unusable``) in ``labels/<source>/quarantine.parquet``; the
    context is spaced by the dataset's ``context_stride`` (in the source fingerprint, so editing it
    re-labels)."""
    cfg = LabelConfig(**(labels or {}))
    stride = registry.datasets[ref.dataset].context_stride
    arts, episodes, problems = [], [], []
    table = upstream[0].payload["episodes_table"]
    for row in pq.read_table(root / table).to_pylist():
        ep = row["episode_id"]
        result = label_episode(row, _timeline(root, ep), cfg, context_stride=stride)
        labels_rel, stats_rel = layout.LABELS.format(episode_id=ep), layout.LABEL_STATS.format(episode_id=ep)
        write_parquet_atomic(result.samples, root / labels_rel)
        write_json_atomic(partial_to_json(result.partial), root / stats_rel)
        arts += [Artefact(labels_rel, "raw_samples", result.samples.num_rows), Artefact(stats_rel, "json")]
        episodes.append(
            {"episode_id": ep, "dataset": row["dataset"], "rows": result.samples.num_rows, "split": row["split"]}
        )
        problems += [(ep, p) for p in result.problems]
    part = layout.LABELS_QUARANTINE.format(source=layout.source_slug(ref.dataset, ref.source))
    quarantine = quarantine_table(quarantine_rows(ref.source, "labels", problems))
    write_parquet_atomic(quarantine, root / part)
    arts.append(Artefact(part, "quarantine", quarantine.num_rows))
    return TaskOutput(arts, {"episodes_table": table, "labelled": episodes, "quarantine": part})


def normalize_task(root: Path, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """Merge the train episodes' stats partials (no other split feeds a scale); per-dataset scales
    (config override, else frozen from the previous ``stats/normalization.json``, else computed; a
    dataset with samples in no train episode: its embodiment's horizon reach); write that file."""
    entries = labelled_entries(upstream)
    train = [e for e in entries if e["split"] in FITTED_SPLITS]
    partials = [
        partial_from_json(json.loads((root / layout.LABEL_STATS.format(episode_id=e["episode_id"])).read_text()))
        for e in train
    ]
    merged = merge_stats(partials)
    untrained = {e["dataset"] for e in entries if e["rows"]} - {e["dataset"] for e in train if e["rows"]}
    reach_m = {
        n: horizon_reach_m(registry.embodiments[registry.datasets[n].embodiment].max_speed_mps) for n in untrained
    }
    path = root / layout.NORMALIZATION
    scales = compute_scales(merged, registry.datasets, previous=read_normalization_json(path), reach_m=reach_m)
    write_normalization_json(path, merged, scales)
    return TaskOutput(
        [Artefact(layout.NORMALIZATION, "json")],
        {
            "scales": {
                name: {"scale_m": s.scale_m, "key": s.key(), "source": s.scale_source}
                for name, s in sorted(scales.items())
            },
            "fitted_on": fitted_record(len(train), sum(e["rows"] for e in train)),
        },
    )


def scale_key(normalize_payload: dict, ref: SourceRef) -> str:
    """What a source's normalised samples depend on: its dataset's scale, nothing else."""
    scale = normalize_payload.get("scales", {}).get(ref.dataset)
    return scale["key"] if scale else "no-scale"


def samples_task(root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """``samples/<episode_id>.parquet``: the raw labels normalised with the dataset's scale."""
    labels, normalize = upstream
    scale = normalize.payload["scales"].get(ref.dataset)
    arts = []
    for e in labels.payload["labelled"]:
        raw = pq.read_table(root / layout.LABELS.format(episode_id=e["episode_id"]))
        if raw.num_rows and scale is None:
            raise ValueError(f"{ref.source}: dataset {ref.dataset!r} has samples but no scale")
        table = normalize_samples(raw, scale["scale_m"] if scale else 1.0)
        rel = layout.SAMPLES.format(episode_id=e["episode_id"])
        write_samples(table, root / rel)
        arts.append(Artefact(rel, "samples", table.num_rows))
    return TaskOutput(
        arts, {"episodes_table": labels.payload["episodes_table"], "labelled": labels.payload["labelled"]}
    )


def shard_group_count(params: dict) -> int:
    """The shard groups of a build (``shards.groups``)."""
    return int((params.get("shards") or {}).get("groups", DEFAULT_GROUPS))


def shard_anchors_key(anchors_payload: dict, refs: list[SourceRef]) -> str:
    """What a shard group depends on from the anchors: their bytes (each target's id is its
    nearest anchor), not the other groups' assignments."""
    return str(anchors_payload.get("anchors_sha256"))


def shard_group_task(
    root: Path,
    group: int,
    refs: tuple[SourceRef, ...],
    registry: Registry,
    *,
    upstream: list[TaskResult],
    shards: dict | None = None,
) -> TaskOutput:
    """One shard group's shards of every split, its indexes and its left-out targets
    (:func:`fleetdata.pipeline.shards.groups.run_shard_group`), from the episodes its sources'
    succeeded samples tasks labelled; with the anchor ids when the anchors task produced anchors."""
    sources = {f"{r.dataset}:{r.source}": r.source for r in refs}
    labelled = [r for r in upstream if r.ok and r.stage == "samples"]
    episodes = [(e["episode_id"], sources[r.label]) for r in labelled for e in r.payload["labelled"]]
    anchors = next((r for r in upstream if r.stage == "anchors"), None)
    with_anchors = anchors is not None and anchors.ok and bool(anchors.payload.get("anchors_sha256"))
    opts = {k: v for k, v in (shards or {}).items() if k in ("chunk_targets", "shard_bytes")}
    result = run_shard_group(root, group, episodes, np.load(root / layout.ANCHORS) if with_anchors else None, **opts)
    quarantine = next(path for path, kind, _ in result.written if kind == "quarantine")
    return TaskOutput(
        [Artefact(*w) for w in result.written], {"group": group, "splits": result.splits, "quarantine": quarantine}
    )


def shards_task(root: Path, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """Every split's shard index, the succeeded shard groups' indexes merged in group order; the
    groups' chunk, sample and excluded-target counts summed per split."""
    groups = [r for r in upstream if r.ok]
    splits: dict[str, dict] = {}
    for r in sorted(groups, key=lambda r: r.payload["group"]):
        for split, counts in r.payload["splits"].items():
            total = splits.setdefault(split, dict.fromkeys(counts, 0))
            for k, v in counts.items():
                total[k] += v
    written = merge_shard_indexes(root, [r.payload["group"] for r in groups])
    return TaskOutput([Artefact(*w) for w in written], {"splits": splits})


def anchors_key(anchors_payload: dict, ref: SourceRef) -> str:
    """What a source's preference pairs depend on from the anchors: the anchors and its scale."""
    return f"{anchors_payload.get('anchors_sha256')}:{anchors_payload.get('scales_m', {}).get(ref.dataset)}"


def preferences_task(
    root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult], preferences: dict | None = None
) -> TaskOutput:
    """Preference pairs from the log's interventions (sources that log control mode only)."""
    ds = registry.datasets[ref.dataset]
    if "control_mode" not in ds.topics:
        return TaskOutput([], {})
    samples, anchors = upstream[0], upstream[-1]  # needs (samples, video), then uses anchors
    rows = pq.read_table(root / samples.payload["episodes_table"]).to_pylist()
    timelines = {r["episode_id"]: _timeline(root, r["episode_id"]) for r in rows}
    anchor_array = np.load(root / layout.ANCHORS) if anchors.payload.get("anchors_sha256") else None
    scale = anchors.payload.get("scales_m", {}).get(ref.dataset)
    cfg = PreferenceConfig(**(preferences or {}))
    result = extract_preferences(
        Path(ref.path), ds, rows, timelines, root / layout.FRAMES_DIR, anchor_array, scale, cfg, source=ref.source
    )
    written = write_preferences(result, root / layout.PREFERENCES_DIR)
    arts = [Artefact(f"{layout.PREFERENCES_DIR}/{w.path}", w.kind, w.rows) for w in written]
    quarantine = next((f"{layout.PREFERENCES_DIR}/{w.path}" for w in written if w.kind == "quarantine"), None)
    payload: dict[str, object] = {"summary": result.summary()}
    if quarantine:
        payload["quarantine"] = quarantine
    return TaskOutput(arts, payload)


def report_parts_task(
    root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult], labels: dict | None = None
) -> TaskOutput:
    """``report_parts/<source>.arrow``: the source's report partial (its timelines, samples and
    frames reduced to mergeable statistics and a few candidates, :mod:`fleetdata.pipeline.report.partials`)."""
    rows = pq.read_table(root / upstream[0].payload["episodes_table"]).to_pylist()
    min_s = LabelConfig(**(labels or {})).min_intervention_s
    rel = write_source_partial(root, ref.dataset, ref.source, rows, min_s)
    return TaskOutput([Artefact(rel, "report_part")], {"partial": rel})


def report_task(root: Path, registry: Registry, *, upstream: list[TaskResult], build: dict) -> TaskOutput:
    """``report/index.html`` with plots and the numbers behind them, from the sources' report
    partials (no timeline, sample or frame file is read); ``build`` identifies the build (name,
    product, params) as its manifest will."""
    parts = sorted(a["path"] for r in upstream if r.ok and r.stage == "report_parts" for a in r.artefacts)
    # the failures the manifest will list, so a section says which stage did not deliver its input
    failures = [{"stage": r.stage, "label": r.label, "error": r.error} for r in upstream if not r.ok]
    summary = build_report(root, manifest={**build, "failures": failures}, registry=registry, partials=parts)
    return report_output(summary)


def report_output(summary: dict) -> TaskOutput:
    """The report task's artefacts (every file the report's ``summary`` lists) and payload; also
    what a standalone ``fleetdata report`` records (:func:`fleetdata.dags.manifest.record_report`)."""
    return TaskOutput(
        [Artefact(f"{layout.REPORT_DIR}/{name}", name.rsplit(".", 1)[-1]) for name in summary["files"]],
        {"sections": sorted(summary["sections"])},
    )
