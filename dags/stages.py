"""The pipeline's stages as DAG task functions: each wraps one stage's library function, writes
its outputs atomically under the build root and returns a :class:`TaskOutput`.

Signature of every task function: ``fn(root: Path, *args, upstream: list[TaskResult], **params)``.
Per-source functions get ``(ref: SourceRef, registry: Registry)``, reductions ``(registry,)``: the
build's registry (packaged plus the spec's entries). It is not part of task keys: a per-source
task's fingerprint holds its own dataset's and embodiment's entries, so editing one entry re-runs
only that dataset's tasks and the reductions over them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.anchors.io import trajectory_hash, write_anchors
from fleetdata.anchors.kmeans import DEFAULT_K, fit_constrained_kmeans
from fleetdata.anchors.metrics import evaluate_anchors
from fleetdata.dags.tasks import Artefact, TaskOutput, TaskResult
from fleetdata.pipeline.ingest.run import merge_tables
from fleetdata.pipeline.ingest.stage import STAGE_VERSION as INGEST_VERSION
from fleetdata.pipeline.digest import tree_sha256
from fleetdata.pipeline.ingest.stage import SourceRef, SplitConfig, ingest_log
from fleetdata.pipeline.labels import LABELS_VERSION, LabelConfig, label_episode
from fleetdata.pipeline.normalize import (
    NORMALIZE_VERSION, compute_scales, merge_stats, normalize_samples, partial_from_json, partial_to_json,
    read_normalization_json, write_normalization_json, write_samples,
)
from fleetdata.pipeline.problems import Problem, quarantine_rows, quarantine_table
from fleetdata.pipeline.preferences.stage import PREFERENCES_VERSION, PreferenceConfig, extract_preferences, write_preferences
from fleetdata.pipeline.report.stage import build_report
from fleetdata.pipeline.shards.stage import SHARDS_VERSION, write_shards
from fleetdata.pipeline.ingest.timeline import TimelineConfig
from fleetdata.pipeline.video.stage import STAGE_VERSION as VIDEO_VERSION
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.pipeline.video.undistort import MapCache
from fleetdata.schemas.atomic import write_json_atomic, write_parquet_atomic
from fleetdata.schemas.registry import Registry

def source_slug(ref: SourceRef) -> str:
    return hashlib.sha256(f"{ref.dataset}\0{ref.source}".encode()).hexdigest()[:16]


def source_fingerprint(ref: SourceRef, registry: Registry) -> str:
    """Content hash of everything a source's tasks read: the log, its calibration and the registry
    entries of its dataset and embodiment (topics, camera view, normalisation, speed limits:
    editing them re-runs that dataset's tasks)."""
    dataset = registry.datasets.get(ref.dataset)
    embodiment = registry.embodiments.get(dataset.embodiment) if dataset else None
    h = hashlib.sha256(f"{ref.dataset}\0{ref.source}\0{ref.robot_instance}\0".encode())
    entries = [dataclasses.asdict(e) if e else None for e in (dataset, embodiment)]
    h.update(json.dumps(entries, sort_keys=True, default=str).encode())
    for path in (ref.path, ref.calibration):
        h.update(_content_hash(path).encode())
    return h.hexdigest()


def _content_hash(path: Path | None) -> str:
    """A file or folder's content hash; a stand-in naming why when it has none (absent,
    unreadable): the ingest task then reports that file, and the rest of the build goes on."""
    if path is None:
        return "none"
    try:
        return tree_sha256(path) if path.exists() else "missing"
    except OSError as exc:
        return f"unreadable: {type(exc).__name__} {exc.errno}"


def ingest_task(root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult], timeline: dict | None = None,
                split: dict | None = None) -> TaskOutput:
    result = ingest_log(ref, registry.datasets, registry.embodiments, TimelineConfig(**(timeline or {})),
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
    return TaskOutput(arts, {"summary": result.summary, "episodes_table": f"{part}/episodes.parquet",
                             "quarantine": f"{part}/quarantine.parquet"})


def failed_task_rows(upstream: list[TaskResult]) -> list[dict]:
    """Quarantine rows for upstream tasks that failed, so a crash is never silent."""
    return [{"source": r.label, "stage": r.stage, "reason": "task_failed", "detail": f"{r.label}: {r.error}",
             "episode_id": None, "t_start_ns": None, "t_end_ns": None} for r in upstream if not r.ok]


def merge_episodes_task(root: Path, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """``episodes.parquet``: every source's episodes, in source order."""
    ok = [r for r in upstream if r.ok]
    episodes = merge_tables([pq.read_table(root / r.payload["episodes_table"]) for r in ok], "episodes")
    write_parquet_atomic(episodes, root / "episodes.parquet")
    return TaskOutput([Artefact("episodes.parquet", "episodes", episodes.num_rows)],
                      {"summaries": [r.payload["summary"] for r in ok]})


def merge_quarantine_task(root: Path, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """``quarantine.parquet``: every stage's quarantine rows plus one per failed task."""
    parts = [pq.read_table(root / r.payload["quarantine"]) for r in upstream if r.ok and "quarantine" in r.payload]
    failed = failed_task_rows(upstream)
    if failed:
        parts.append(quarantine_table(failed))
    quarantine = merge_tables(parts, "quarantine")
    write_parquet_atomic(quarantine, root / "quarantine.parquet")
    return TaskOutput([Artefact("quarantine.parquet", "quarantine", quarantine.num_rows)],
                      {"rows": quarantine.num_rows, "failed": len(failed)})


def video_task(root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult], video: dict | None = None) -> TaskOutput:
    """``frames/<episode_id>.parquet``: each episode's ticks undistorted to 352x128 JPEG, the log
    decoded once for all its episodes; undecodable spans become quarantine rows."""
    ingest = upstream[0].payload
    rows = pq.read_table(root / ingest["episodes_table"]).to_pylist()
    episodes = [(r["episode_id"], pq.read_table(root / f"timeline/{r['episode_id']}.parquet")) for r in rows]
    ds = registry.datasets[ref.dataset]
    opts = video or {}
    result = undistort_log(ref.path, ds, episodes, ref.calibration, None, root, jpeg_quality=opts.get("jpeg_quality", 90),
                           cache=MapCache(), source=ref.source)
    part = f"video/{source_slug(ref)}/quarantine.parquet"
    write_parquet_atomic(result.quarantine, root / part)
    arts = [Artefact(f"frames/{ep}.parquet", "frames", n) for ep, n in sorted(result.frames.items())]
    arts.append(Artefact(part, "quarantine", result.quarantine.num_rows))
    return TaskOutput(arts, {"episodes_table": ingest["episodes_table"], "quarantine": part, "view_id": result.view_id,
                             "summary": result.summary})


def labels_task(root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult], labels: dict | None = None) -> TaskOutput:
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
        result = label_episode(row, pq.read_table(root / f"timeline/{ep}.parquet"), cfg, context_stride=stride)
        write_parquet_atomic(result.samples, root / f"labels/{ep}.parquet")
        write_json_atomic(partial_to_json(result.partial), root / f"labels/{ep}.stats.json")
        arts += [Artefact(f"labels/{ep}.parquet", "raw_samples", result.samples.num_rows),
                 Artefact(f"labels/{ep}.stats.json", "json")]
        episodes.append({"episode_id": ep, "dataset": row["dataset"], "rows": result.samples.num_rows})
        problems += [(ep, p) for p in result.problems]
    part = f"labels/{source_slug(ref)}/quarantine.parquet"
    quarantine = quarantine_table(quarantine_rows(ref.source, "labels", problems))
    write_parquet_atomic(quarantine, root / part)
    arts.append(Artefact(part, "quarantine", quarantine.num_rows))
    return TaskOutput(arts, {"episodes_table": table, "labelled": episodes, "quarantine": part})


def normalize_task(root: Path, registry: Registry, *, upstream: list[TaskResult]) -> TaskOutput:
    """Merge every episode's stats partial; per-dataset scales (config override, else frozen from
    the previous ``stats/normalization.json``, else computed); write that file."""
    partials = [partial_from_json(json.loads((root / f"labels/{e['episode_id']}.stats.json").read_text()))
                for r in upstream if r.ok for e in r.payload["labelled"]]
    merged = merge_stats(partials)
    path = root / "stats/normalization.json"
    scales = compute_scales(merged, registry.datasets, previous=read_normalization_json(path))
    write_normalization_json(path, merged, scales)
    return TaskOutput([Artefact("stats/normalization.json", "json")],
                      {"scales": {name: {"scale_m": s.scale_m, "key": s.key(), "source": s.scale_source}
                                  for name, s in sorted(scales.items())}})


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
        raw = pq.read_table(root / f"labels/{e['episode_id']}.parquet")
        if raw.num_rows and scale is None:
            raise ValueError(f"{ref.source}: dataset {ref.dataset!r} has samples but no scale")
        table = normalize_samples(raw, scale["scale_m"] if scale else 1.0)
        write_samples(table, root / f"samples/{e['episode_id']}.parquet")
        arts.append(Artefact(f"samples/{e['episode_id']}.parquet", "samples", table.num_rows))
    return TaskOutput(arts, {"episodes_table": labels.payload["episodes_table"], "labelled": labels.payload["labelled"]})


def anchors_task(root: Path, registry: Registry, *, upstream: list[TaskResult], anchors: dict | None = None) -> TaskOutput:
    """K anchors by constrained K-means over the normalised trajectories, then every sample's
    nearest anchor: ``anchors/`` (anchors.npy, anchors_m.npz, anchors.json with quality
    metrics) and ``anchors/assignment.parquet`` (episode_id, tick, anchor_id)."""
    opts = {"k": DEFAULT_K, "seed": 0, "sample_size": None} | (anchors or {})
    files = [root / f"samples/{e['episode_id']}.parquet" for r in upstream if r.ok for e in r.payload["labelled"]]
    cols = ["episode_id", "tick", "dataset_id", "split", "traj_norm", "scale_m"]
    table = pa.concat_tables([pq.read_table(f, columns=cols) for f in files]) if files else None
    if table is None or table.num_rows == 0:
        return TaskOutput([], {"anchors_sha256": None, "scales_m": {}})
    traj = table.column("traj_norm").combine_chunks().flatten().to_numpy().reshape(-1, 20, 3).astype(np.float64)
    scale = table.column("scale_m").to_numpy().astype(np.float64)
    # Fit on every sample (anchors are a vocabulary of motions, not a predictor; fitting on all
    # splits keeps size_min meaningful for the assignment that the shards carry).
    fit = fit_constrained_kmeans(traj, k=min(opts["k"], len(traj)), seed=opts["seed"], sample_size=opts["sample_size"])
    evaluation = evaluate_anchors(traj, fit.anchors, fit.labels, scale)
    nearest = evaluation.nearest
    names = {d.id: d.name for d in registry.datasets.values()}
    ids = table.column("dataset_id").to_numpy()
    scales_m = {names[int(i)]: float(scale[ids == i][0]) for i in np.unique(ids)}
    written = write_anchors(root / "anchors", fit, scales_m, evaluation, data_hash=trajectory_hash(traj))
    assignment = pa.table({"episode_id": table.column("episode_id"), "tick": table.column("tick"),
                           "anchor_id": pa.array(nearest.astype(np.int16))})
    write_parquet_atomic(assignment, root / "anchors/assignment.parquet")
    arts = [Artefact(f"anchors/{p.name}", p.suffix.lstrip(".")) for p in written.values()]
    arts.append(Artefact("anchors/assignment.parquet", "anchor_assignment", assignment.num_rows))
    digest = hashlib.sha256((root / "anchors/anchors.npy").read_bytes()).hexdigest()
    return TaskOutput(arts, {"anchors_sha256": digest, "scales_m": scales_m, "k": int(fit.anchors.shape[0])})


def shards_task(root: Path, registry: Registry, *, upstream: list[TaskResult], shards: dict | None = None) -> TaskOutput:
    """Parquet and WebDataset shards per split from frames/ and samples/ (anchor ids joined in);
    targets left out for a missing frame (a context frame, or one between two at a context stride
    above 1) become ``shards/quarantine.parquet`` rows. Each chunk's context stride is its samples'."""
    opts = shards or {}
    anchors = next((r for r in upstream if r.ok and r.stage == "anchors"), None)
    assignment = None
    if anchors is not None and anchors.payload.get("anchors_sha256"):
        a = pq.read_table(root / "anchors/assignment.parquet").to_pydict()
        assignment = {(e, int(t)): int(k) for e, t, k in zip(a["episode_id"], a["tick"], a["anchor_id"])}
    files = sorted({e["episode_id"] for r in upstream if r.ok and r.stage == "samples" for e in r.payload["labelled"]})
    by_split: dict[str, list[str]] = {}
    for ep in files:  # an episode lies in one split: read each samples file once, for its split only
        split = pq.read_table(root / f"samples/{ep}.parquet", columns=["split"]).column("split")
        if len(split):
            by_split.setdefault(split[0].as_py(), []).append(ep)

    def samples_with_anchors(episodes: list[str]):
        for ep in episodes:
            t = pq.read_table(root / f"samples/{ep}.parquet")
            if assignment is not None:
                ids = [assignment.get((ep, int(k))) for k in t.column("tick").to_pylist()]
                t = t.set_column(t.schema.get_field_index("anchor_id"), t.schema.field("anchor_id"),
                                 pa.array(ids, pa.int16()))
            yield t

    episodes = pq.read_table(root / "episodes.parquet", columns=["episode_id", "source"]).to_pydict()
    source_of = dict(zip(episodes["episode_id"], episodes["source"]))
    arts, counts, rows = [], {}, []
    for split in ("train", "val", "test"):
        report = write_shards(root / "frames", samples_with_anchors(by_split.get(split, [])), root, split,
                              **{k: v for k, v in opts.items() if k in ("chunk_targets", "shard_bytes")})
        arts += [Artefact(s.path, "shard", s.n_samples) for s in report.shards]
        arts += [Artefact(p, "json") for p in report.indexes]
        counts[split] = {"chunks": report.n_chunks, "samples": report.n_samples, "excluded": report.n_excluded}
        for s in report.excluded_spans:
            detail = (f"episode {s.episode_id}: {s.n_targets} target(s) at ticks {s.first_tick}..{s.last_tick} "
                      f"left out of the {split} shards: {s.why}")
            rows += quarantine_rows(source_of.get(s.episode_id, s.episode_id), "shards",
                                    [(s.episode_id, Problem("missing_frame", detail, s.t_start_ns, s.t_end_ns))])
    quarantine = quarantine_table(rows)
    write_parquet_atomic(quarantine, root / "shards/quarantine.parquet")
    arts.append(Artefact("shards/quarantine.parquet", "quarantine", quarantine.num_rows))
    return TaskOutput(arts, {"splits": counts, "quarantine": "shards/quarantine.parquet"})


def anchors_key(anchors_payload: dict, ref: SourceRef) -> str:
    """What a source's preference pairs depend on from the anchors: the anchors and its scale."""
    return f"{anchors_payload.get('anchors_sha256')}:{anchors_payload.get('scales_m', {}).get(ref.dataset)}"


def preferences_task(root: Path, ref: SourceRef, registry: Registry, *, upstream: list[TaskResult],
                     preferences: dict | None = None) -> TaskOutput:
    """Preference pairs from the log's interventions (sources that log control mode only)."""
    ds = registry.datasets[ref.dataset]
    if "control_mode" not in ds.topics:
        return TaskOutput([], {})
    samples, anchors = upstream[0], upstream[-1]  # needs (samples, video), then uses anchors
    rows = pq.read_table(root / samples.payload["episodes_table"]).to_pylist()
    timelines = {r["episode_id"]: pq.read_table(root / f"timeline/{r['episode_id']}.parquet") for r in rows}
    anchor_array = np.load(root / "anchors/anchors.npy") if anchors.payload.get("anchors_sha256") else None
    scale = anchors.payload.get("scales_m", {}).get(ref.dataset)
    cfg = PreferenceConfig(**(preferences or {}))
    result = extract_preferences(ref.path, ds, rows, timelines, root / "frames", anchor_array, scale, cfg)
    written = write_preferences(result, root / "preferences")
    arts = [Artefact(f"preferences/{w.path}", w.kind, w.rows) for w in written]
    quarantine = next((f"preferences/{w.path}" for w in written if w.kind == "quarantine"), None)
    payload = {"summary": result.summary()}
    if quarantine:
        payload["quarantine"] = quarantine
    return TaskOutput(arts, payload)


def report_task(root: Path, registry: Registry, *, upstream: list[TaskResult], build: dict) -> TaskOutput:
    """``report/index.html`` with plots and the numbers behind them; ``build`` identifies the
    build (name, product, params) as its manifest will."""
    summary = build_report(root, manifest=build, registry=registry)
    return TaskOutput([Artefact(f"report/{name}", name.rsplit(".", 1)[-1]) for name in summary["files"]],
                      {"sections": sorted(summary["sections"])})
