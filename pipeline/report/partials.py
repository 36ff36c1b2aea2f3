"""The report's numbers as small mergeable partials, one per source, so the report task merges
partials instead of scanning every timeline, sample and frame file of the build.

:func:`source_partial` reads one source's timelines, samples, frames (two small columns, plus the
JPEGs of its few candidates) and view geometry and returns a :class:`Partial`: ``stats`` (a JSON
document of counts, integer sums, min / max, fixed-bin histograms, quantile sketches, per-episode
row counts, intervention spans and deployment sums) and ``candidates`` (an Arrow table of the fan
trajectories and the contact-sheet / gallery frames, JPEG bytes included, so the report never
opens a frame file). :func:`merge_partials` merges any number of them; it is associative and
commutative, bit for bit (:func:`partial_bytes` of any grouping and order are the same bytes), and
equals the partial of all those sources' episodes at once, because:

- every sum is of integers: counts, and means as sums of values rounded to whole micro-units
  (``round(x·1e6)``, so a reported mean is within 5e-7 of the exact mean of the values);
- min / max and fixed-bin histogram counts merge exactly;
- quantiles come from a sketch: counts in fine fixed bins of width ``w`` (:data:`SKETCH_WIDTHS`:
  frame offsets 0.01 ms, binned on the integer nanoseconds, goal fit residuals 1 mm); the reported
  p-quantile is the midpoint of the bin holding the exact quantile element floor(q·(n-1)),
  clamped to [min, max]: within w/2 of the exact value;
- candidates are the :data:`FAN_CANDIDATES` (fan) and :data:`FRAME_CANDIDATES` (frames: the
  contact sheet, and the gallery takes the first :data:`GALLERY_CANDIDATES` of them) rows with the
  smallest seeded hash of (episode_id, tick) per dataset (:func:`tick_hashes`, ties by episode and
  tick): each source keeps its own smallest, the merge the smallest overall, so the choice does
  not depend on how sources are grouped;
- row lists (episodes, spans, days) are concatenated and sorted by their keys.

Cost: a source's partial is O(its ticks) to compute (once, in its own task) and O(1) to merge:
about :data:`FRAME_CANDIDATES` JPEGs, :data:`FAN_CANDIDATES` trajectories, a few hundred histogram
and sketch bins and one row per episode, intervention and day; the report's merge is O(sources),
independent of the number of frames. On disk a partial is an Arrow IPC stream (the candidates) whose
schema metadata holds the stats document (JSON; its integer arrays as base64 of little-endian
integers) and the list of files it was computed from.
"""

from __future__ import annotations

import base64
import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc

from fleetdata.pipeline.report import data as rd
from fleetdata.pipeline.report import deployment as dm
from fleetdata.schemas import layout
from fleetdata.schemas.tables import CONTEXT_TICKS, HORIZON_WAYPOINTS
from fleetdata.storage.atomic import write_bytes_atomic

# 2: view coverage per dataset; the gallery candidates' goal, speed, traj_norm and context thumbnails
STAGE_VERSION = "2"
FAN_SEED, FRAME_SEED = 23, 19
FAN_CANDIDATES = 150  # the report's fan: trajectories per dataset
FRAME_CANDIDATES = 12  # the contact sheet: frames per dataset
GALLERY_CANDIDATES = 4  # the gallery: the first of those, drawn with their trajectory
ROLES = {"fan": FAN_CANDIDATES, "frame": FRAME_CANDIDATES}
MICRO = 1e6  # sums of values are of round(value · MICRO)
SKETCH_WIDTHS = {"frame_offset_ms": 0.01, "goal_fit_rms_m": 0.001}
FRAME_OFFSET_SKETCH_NS = 10_000  # frame offsets are binned on their integer ns: 0.01 ms
META_KEY = b"fleetdata.report_part"
FILES_KEY = b"fleetdata.report_part.files"
MOTION = ("speed_mps", "yaw_rate_radps", "path_length_4s_m", "curvature_radpm")
SYNC = ("frame_offset_ms", "goal_fit_rms_m")
FLAGS = ("stationary", "reversing", "near_intervention", "clipped")
# view_episodes: episodes whose views.json records a coverage; partial_view_episodes: those below 1
COUNTS = ("samples", *FLAGS, "valid_ticks", "stopped_ticks", "gps_goals", "view_episodes", "partial_view_episodes")
TRAJ = pa.list_(pa.float32(), HORIZON_WAYPOINTS * 3)
# the gallery's context strip: each context frame as a JPEG thumbnail of 1/CONTEXT_THUMB_DIV the frame size
CONTEXT_THUMB_DIV = 3
CONTEXT_THUMB_QUALITY = 85
CANDIDATES = pa.schema(
    [
        pa.field("dataset_id", pa.int16()),
        pa.field("role", pa.string()),
        pa.field("hash", pa.uint64()),
        pa.field("episode_id", pa.string()),
        pa.field("tick", pa.int32()),
        pa.field("traj_m", TRAJ),
        pa.field("jpeg", pa.binary()),
        pa.field("width", pa.int16()),
        pa.field("height", pa.int16()),
        pa.field("view", pa.string()),  # the episode's view geometry (schemas.view, to_dict) as JSON
        # gallery candidates only (the first GALLERY_CANDIDATES frame rows per dataset of a source):
        pa.field("traj_norm", TRAJ),  # for the nearest anchor, as the shards compute it
        pa.field("goal_xy_m", pa.list_(pa.float32(), 2)),
        pa.field("goal_source", pa.string()),
        pa.field("speed_mps", pa.float32()),  # timeline v_mps at the tick
        pa.field("context_stride", pa.int16()),
        # thumbnails of the 11 context frames, oldest first (null where frames/ has no row for the tick)
        pa.field("context", pa.list_(pa.binary())),
    ]
)
SORT_KEYS = [(k, "ascending") for k in ("dataset_id", "role", "hash", "episode_id", "tick")]


@dataclass(frozen=True)
class Partial:
    """``stats``: the JSON document of the module docstring; ``candidates``: rows of
    :data:`CANDIDATES`, sorted by :data:`SORT_KEYS`, at most ``ROLES[role]`` per dataset and role;
    ``files``: (path, size) of every file a source's partial was computed from (how a standalone
    report knows it is still fresh; not merged: a merged partial has none)."""

    stats: dict
    candidates: pa.Table
    files: tuple[tuple[str, int], ...] = ()


def partial_path(dataset: str, source: str) -> str:
    """A source's partial, relative to the build root."""
    return layout.REPORT_PART.format(source=layout.source_slug(dataset, source))


# --- hashing ------------------------------------------------------------------------------------

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def tick_hashes(seed: int, episode_id: str, ticks: np.ndarray) -> np.ndarray:
    """A seeded 64-bit hash of (episode_id, tick) per tick: sha256 of the seed and id, mixed with
    the tick by splitmix64 (numpy uint64 arithmetic: the same on every platform and version)."""
    base = np.uint64(int.from_bytes(hashlib.sha256(f"{seed}\0{episode_id}".encode()).digest()[:8], "little"))
    with np.errstate(over="ignore"):
        z = base + np.asarray(ticks, np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return (z ^ (z >> np.uint64(31))) & _M64


# --- per-source statistics ----------------------------------------------------------------------


def _moments(values: np.ndarray) -> list:
    """[n, sum of round(v · MICRO), min, max] of the finite ``values`` (min / max None when n = 0)."""
    v = values[np.isfinite(values)]
    if not len(v):
        return [0, 0, None, None]
    return [int(len(v)), int(np.round(v * MICRO).astype(np.int64).sum()), float(v.min()), float(v.max())]


def _hist(values: np.ndarray, spec: rd.BinSpec) -> np.ndarray:
    """Dense counts of the finite ``values`` in ``spec``'s bins (the same float64 binning as
    :meth:`BinSpec.index`)."""
    v = values[np.isfinite(values)]
    idx = np.clip(np.floor((v - spec.lo) / spec.width), 0, spec.n - 1).astype(np.int64)
    return np.bincount(idx, minlength=spec.n).astype(np.int64)


def _sketch(bins: np.ndarray) -> list[np.ndarray]:
    """[bins, counts] (int64 arrays) of integer bin indices, ascending."""
    values, counts = np.unique(np.asarray(bins, np.int64), return_counts=True)
    return [values, counts.astype(np.int64)]


def _read(files: list[Path], columns: list[str]) -> pl.DataFrame | None:
    return pl.read_parquet(files, columns=columns) if files else None


def _dataset_part(
    dataset_id: int, tl: pl.DataFrame | None, samples: pl.DataFrame | None, frames, coverage: Sequence[float] = ()
) -> dict:
    """The per-dataset statistics of one dataset's rows of a source (any may be None: absent);
    ``coverage``: its episodes' view coverages (views.json; those that record one)."""
    out: dict = {"hist": {}, "moments": {}, "sketch": {}, "counts": dict.fromkeys(COUNTS, 0)}
    if len(coverage):
        cov = np.asarray(coverage, np.float64)
        out["hist"]["view_coverage"] = _hist(cov, rd.COVERAGE_BINS)
        out["moments"]["view_coverage"] = _moments(cov)
        out["counts"]["view_episodes"] = len(cov)
        out["counts"]["partial_view_episodes"] = int((cov < 1.0).sum())
    if tl is not None:
        valid = tl.filter(pl.col("valid"))
        speed = valid["v_mps"].cast(pl.Float64).to_numpy()
        for q, v in (("speed_mps", speed), ("yaw_rate_radps", valid["w_radps"].cast(pl.Float64).to_numpy())):
            out["hist"][q], out["moments"][q] = _hist(v, rd.HISTOGRAMS[q]), _moments(v)
        out["counts"]["valid_ticks"] = valid.height
        out["counts"]["stopped_ticks"] = int((np.abs(speed) < rd.STOP_SPEED_MPS).sum())
        offset_ns = np.abs(tl.filter(pl.col("frame_index") >= 0)["frame_offset_ns"].to_numpy().astype(np.int64))
        offsets = offset_ns.astype(np.float64) / 1e6
        out["hist"]["frame_offset_ms"] = _hist(offsets, rd.SYNC_HISTOGRAMS["frame_offset_ms"])
        out["moments"]["frame_offset_ms"] = _moments(offsets)
        out["sketch"]["frame_offset_ms"] = _sketch(offset_ns // FRAME_OFFSET_SKETCH_NS)
    if samples is not None:
        motion = samples.select(
            rd.path_length_expr().alias("path_length_4s_m"),
            pl.col("traj_m").arr.get(3 * HORIZON_WAYPOINTS - 1).cast(pl.Float64).alias("yaw_4s_rad"),
        )
        path = motion["path_length_4s_m"].to_numpy()
        yaw = motion["yaw_4s_rad"].to_numpy()
        with np.errstate(divide="ignore", invalid="ignore"):
            curvature = np.where(path >= rd.CURVATURE_MIN_PATH_M, yaw / path, np.nan)
        for q, v in (("path_length_4s_m", path), ("curvature_radpm", curvature)):
            out["hist"][q], out["moments"][q] = _hist(v, rd.HISTOGRAMS[q]), _moments(v)
        counts = out["counts"]
        counts["samples"] = samples.height
        for f in FLAGS:
            counts[f] = int(samples[f].sum())
        counts["gps_goals"] = int((samples["goal_source"] == "gps").sum())
        rms = samples["goal_fit_rms_m"].cast(pl.Float64).to_numpy()
        finite = rms[np.isfinite(rms)]
        out["hist"]["goal_fit_rms_m"] = _hist(rms, rd.SYNC_HISTOGRAMS["goal_fit_rms_m"])
        out["moments"]["goal_fit_rms_m"] = _moments(rms)
        out["sketch"]["goal_fit_rms_m"] = _sketch(np.floor(finite / SKETCH_WIDTHS["goal_fit_rms_m"]))
        ids = samples["anchor_id"].drop_nulls().cast(pl.Int64).to_numpy()
        out["anchor_ids"] = _sketch(ids)
    if frames is not None:
        views = frames.group_by("view_id", "width", "height").agg(pl.len().alias("frames"))
        out["views"] = sorted([str(v), int(w), int(h), int(n)] for v, w, h, n in views.iter_rows())
    return out


def _bottom(rows: pl.DataFrame, n: int) -> pl.DataFrame:
    """The ``n`` rows of smallest (hash, episode_id, tick) per dataset_id."""
    return rows.sort("dataset_id", "hash", "episode_id", "tick").group_by("dataset_id", maintain_order=True).head(n)


def _candidates(
    root: Path, samples: pl.DataFrame | None, frames: pl.DataFrame | None, views: Mapping, tl: pl.DataFrame | None
) -> pa.Table:
    """The source's fan and frame candidates (module docstring), JPEGs read for the chosen frames
    only; the first :data:`GALLERY_CANDIDATES` frame rows per dataset also carry what the gallery
    draws: traj_norm, goal, speed at the tick and the context frames' thumbnails."""
    if samples is None or samples.height == 0:
        return CANDIDATES.empty_table()
    keyed = samples.select("dataset_id", "episode_id", "tick", "traj_m").with_columns(
        pl.Series("fan_hash", _hashes(FAN_SEED, samples), pl.UInt64),
        pl.Series("frame_hash", _hashes(FRAME_SEED, samples), pl.UInt64),
    )
    parts = [_bottom(keyed.rename({"fan_hash": "hash"}), FAN_CANDIDATES).with_columns(pl.lit("fan").alias("role"))]
    if frames is not None and frames.height:
        framed = keyed.join(frames.select("episode_id", "tick", "width", "height"), on=["episode_id", "tick"])
        chosen = _bottom(framed.rename({"frame_hash": "hash"}), FRAME_CANDIDATES)
        gallery = _gallery_rows(chosen, samples, tl)
        context_ticks = {
            (e, t - k * s)
            for e, t, s in gallery.select("episode_id", "tick", "context_stride").iter_rows()
            for k in range(CONTEXT_TICKS, -1, -1)
        }
        wanted: dict[str, set[int]] = {}
        for e, t in [*chosen.select("episode_id", "tick").iter_rows(), *context_ticks]:
            wanted.setdefault(e, set()).add(int(t))
        jpegs = {}
        for episode_id, ticks in sorted(wanted.items()):
            path = root / layout.FRAMES.format(episode_id=episode_id)
            got = pl.read_parquet(path, columns=["tick", "jpeg"]).filter(pl.col("tick").is_in(sorted(ticks)))
            jpegs.update({(episode_id, int(t)): j for t, j in got.iter_rows()})
        thumbs = {k: context_thumbnail(jpegs[k]) if k in jpegs else None for k in sorted(context_ticks)}
        gallery = gallery.with_columns(
            pl.Series(
                "context",
                [
                    [thumbs[(e, t - k * s)] for k in range(CONTEXT_TICKS, -1, -1)]
                    for e, t, s in gallery.select("episode_id", "tick", "context_stride").iter_rows()
                ],
                pl.List(pl.Binary),
            )
        )
        chosen = chosen.join(gallery, on=["episode_id", "tick"], how="left", maintain_order="left").with_columns(
            pl.Series("jpeg", [jpegs[(e, t)] for e, t in chosen.select("episode_id", "tick").iter_rows()], pl.Binary),
            pl.Series(
                "view",
                [json.dumps(views[e], sort_keys=True) if e in views else None for e in chosen["episode_id"]],
                pl.String,
            ),
            pl.lit("frame").alias("role"),
        )
        parts.append(chosen)
    table = pl.concat([p.drop("fan_hash", "frame_hash", strict=False) for p in parts], how="diagonal_relaxed")
    return _conform(table.to_arrow())


def _gallery_rows(chosen: pl.DataFrame, samples: pl.DataFrame, tl: pl.DataFrame | None) -> pl.DataFrame:
    """episode_id, tick and the gallery's columns (speed null without a timeline) of the first
    GALLERY_CANDIDATES frame candidates per dataset (``chosen`` is in hash order per dataset)."""
    first = chosen.group_by("dataset_id", maintain_order=True).head(GALLERY_CANDIDATES).select("episode_id", "tick")
    cols = ("traj_norm", "goal_xy_m", "goal_source", "context_stride")
    rows = first.join(samples.select("episode_id", "tick", *cols), on=["episode_id", "tick"], how="left")
    if tl is None:
        return rows.with_columns(pl.lit(None, pl.Float32).alias("speed_mps"))
    speed = tl.select("episode_id", "tick", pl.col("v_mps").cast(pl.Float32).alias("speed_mps"))
    return rows.join(speed, on=["episode_id", "tick"], how="left", maintain_order="left")


def context_thumbnail(jpeg: bytes) -> bytes | None:
    """A frame's JPEG at 1/CONTEXT_THUMB_DIV of its size (area-averaged) as JPEG: a context strip
    cell; None when it does not decode (the gallery draws an empty cell)."""
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        return None
    h, w = bgr.shape[:2]
    small = cv2.resize(bgr, (w // CONTEXT_THUMB_DIV, h // CONTEXT_THUMB_DIV), interpolation=cv2.INTER_AREA)
    return cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, CONTEXT_THUMB_QUALITY])[1].tobytes()


def _hashes(seed: int, samples: pl.DataFrame) -> np.ndarray:
    out = np.empty(samples.height, np.uint64)
    ids, ticks = samples["episode_id"].to_numpy(), samples["tick"].to_numpy()
    for e in np.unique(ids):
        at = ids == e
        out[at] = tick_hashes(seed, str(e), ticks[at])
    return out


def _conform(table: pa.Table) -> pa.Table:
    """``table`` with exactly the :data:`CANDIDATES` columns and types (absent ones null), sorted."""
    cols = [
        table.column(f.name).cast(f.type) if f.name in table.column_names else pa.nulls(table.num_rows, f.type)
        for f in CANDIDATES
    ]
    return pa.Table.from_arrays(cols, schema=CANDIDATES).sort_by(SORT_KEYS).combine_chunks()


def _existing(root: Path, template: str, episode_ids: Sequence[str]) -> list[Path]:
    return [p for p in (root / template.format(episode_id=e) for e in episode_ids) if p.is_file()]


def source_partial(
    root: Path, episodes: Sequence[Mapping], views: Mapping[str, dict], min_takeover_s: float
) -> Partial:
    """The partial of ``episodes`` (rows of the episodes table: episode_id, dataset_id,
    has_control_mode; usually one source's) from their files under the build ``root``; ``views``:
    episode id -> view geometry dict (``video/<source>/views.json``'s ``episodes``);
    ``min_takeover_s``: the shortest manual run that is a takeover (the labels parameter)."""
    root = Path(root)
    ids = sorted(str(e["episode_id"]) for e in episodes)
    dataset_of = pl.DataFrame(
        {
            "episode_id": [str(e["episode_id"]) for e in episodes],
            "dataset_id": [int(e["dataset_id"]) for e in episodes],
        },
        schema={"episode_id": pl.String, "dataset_id": pl.Int16},
    )
    files = {k: _existing(root, t, ids) for k, t in (("timeline", layout.TIMELINE), ("samples", layout.SAMPLES))}
    files["frames"] = _existing(root, layout.FRAMES, ids)
    tl = _read(files["timeline"], ["episode_id", "tick", "t_ns", "valid", "v_mps", "w_radps", "frame_index",
                                   "frame_offset_ns", "control_mode", "x_m", "y_m"])  # fmt: skip
    samples = _read(files["samples"], ["episode_id", "dataset_id", "tick", "traj_m", "goal_source", "goal_fit_rms_m",
                                       *FLAGS, "anchor_id", "traj_norm", "goal_xy_m", "context_stride"])  # fmt: skip
    frames = _read(files["frames"], ["episode_id", "tick", "view_id", "width", "height"])
    if tl is not None:
        tl = tl.join(dataset_of, on="episode_id", how="inner", maintain_order="left")
    if frames is not None:
        frames = frames.join(dataset_of, on="episode_id", how="inner", maintain_order="left")
    datasets = {}
    for d in sorted(set(dataset_of["dataset_id"].to_list())):
        pick = lambda df: None if df is None else df.filter(pl.col("dataset_id") == d)  # noqa: E731
        coverage = [
            views[e]["coverage"]
            for e, de in dataset_of.iter_rows()
            if de == d and views.get(e, {}).get("coverage") is not None
        ]
        datasets[str(d)] = _dataset_part(d, pick(tl), pick(samples), pick(frames), coverage)
    per_file = {k: {p.stem: p for p in v} for k, v in files.items()}
    row_counts = {  # a table is None exactly when its input has no files
        k: df["episode_id"].value_counts() if df is not None else None
        for k, df in (("frames", frames), ("samples", samples))
    }
    counts = {k: dict(c.iter_rows()) if c is not None else {} for k, c in row_counts.items()}
    episode_rows = [
        [e, *(counts[k].get(e, 0) if e in per_file[k] else None for k in ("frames", "samples"))] for e in ids
    ]
    spans, days = [], []
    if tl is not None:
        found = rd.manual_spans(tl.lazy(), min_takeover_s)
        spans = [list(r) for r in found.select("episode_id", "start_tick", "end_tick", "kind").iter_rows()]
        control = [str(e["episode_id"]) for e in episodes if e["has_control_mode"]]
        day_rows = dm.days_of(tl.lazy(), control, found)
        days = [list(r) for r in day_rows.select("episode_id", "day", *dm.SUMS).iter_rows()]
    read = tuple(sorted((p.relative_to(root).as_posix(), p.stat().st_size) for v in files.values() for p in v))
    stats = {
        "version": STAGE_VERSION,
        "min_takeover_s": float(min_takeover_s),
        "inputs": {k: bool(v) for k, v in files.items()},
        "episodes": episode_rows,
        "datasets": datasets,
        "spans": sorted(spans),
        "days": sorted(days),
        # the gallery draws preference pairs (fleet episodes with control mode) through these
        "pair_views": sorted(
            [str(e["episode_id"]), json.dumps(views[e["episode_id"]], sort_keys=True)]
            for e in episodes
            if e["has_control_mode"] and e["episode_id"] in views
        ),
    }
    return Partial(stats, _candidates(root, samples, frames, views, tl), read)


# --- merging ------------------------------------------------------------------------------------


def _sum_arrays(arrays: list[np.ndarray]) -> np.ndarray:
    return np.stack(arrays).sum(axis=0, dtype=np.int64)


def _merge_moments(ms: list[list]) -> list:
    lo = [m[2] for m in ms if m[2] is not None]
    hi = [m[3] for m in ms if m[3] is not None]
    return [sum(m[0] for m in ms), sum(m[1] for m in ms), min(lo) if lo else None, max(hi) if hi else None]


def _merge_sketch(sketches: list[list]) -> list[np.ndarray]:
    bins = np.concatenate([np.asarray(s[0], np.int64) for s in sketches])
    counts = np.concatenate([np.asarray(s[1], np.int64) for s in sketches])
    values, inverse = np.unique(bins, return_inverse=True)
    total = np.zeros(len(values), np.int64)
    np.add.at(total, inverse, counts)
    return [values, total]


def _merge_views(lists: list[list]) -> list:
    total: dict[tuple, int] = {}
    for rows in lists:
        for v, w, h, n in rows:
            total[(v, w, h)] = total.get((v, w, h), 0) + n
    return [[*k, n] for k, n in sorted(total.items())]


def _merge_section(entries: list[dict], merge) -> dict:
    names = sorted({q for e in entries for q in e})
    return {q: merge([e[q] for e in entries if q in e]) for q in names}


def _merge_dataset(entries: list[dict]) -> dict:
    out: dict = {
        "hist": _merge_section([e["hist"] for e in entries], _sum_arrays),
        "moments": _merge_section([e["moments"] for e in entries], _merge_moments),
        "sketch": _merge_section([e["sketch"] for e in entries], _merge_sketch),
        "counts": {k: sum(e["counts"][k] for e in entries) for k in COUNTS},
    }
    for key, merge in (("anchor_ids", _merge_sketch), ("views", _merge_views)):
        found = [e[key] for e in entries if key in e]
        if found:
            out[key] = merge(found)
    return out


LISTS = ("episodes", "spans", "days", "pair_views")  # row lists: concatenated, then sorted


def _merge_stats(stats: list[dict]) -> dict:
    """The stats documents merged at once (n-ary: one sort of the row lists, not one per pair)."""
    first = stats[0]
    if any(s["version"] != first["version"] or s["min_takeover_s"] != first["min_takeover_s"] for s in stats):
        raise ValueError("report partials of different versions or min_takeover_s do not merge")
    by_dataset: dict[str, list[dict]] = {}
    for s in stats:
        for d, part in s["datasets"].items():
            by_dataset.setdefault(d, []).append(part)
    rows = lambda key: sorted(r for s in stats for r in s[key])  # noqa: E731
    return {
        "version": first["version"],
        "min_takeover_s": first["min_takeover_s"],
        "inputs": {k: any(s["inputs"][k] for s in stats) for k in first["inputs"]},
        "episodes": sorted((r for s in stats for r in s["episodes"]), key=lambda r: r[0]),
        "datasets": {d: _merge_dataset(by_dataset[d]) for d in sorted(by_dataset, key=int)},
        "spans": rows("spans"),
        "days": rows("days"),
        "pair_views": rows("pair_views"),
    }


def _keep_smallest(tables: Sequence[pa.Table]) -> pa.Table:
    """The first ``ROLES[role]`` rows per dataset and role of ``tables`` together, in
    :data:`SORT_KEYS` order. Per dataset and role, only rows whose hash is at most the n-th
    smallest (a numpy partition) go on to the exact sort (ties by episode and tick), and the kept
    rows are taken table by table, so only their JPEGs are copied (the others may stay in
    memory-mapped files)."""
    tables = [t for t in tables if t.num_rows]
    if not tables:
        return CANDIDATES.empty_table()
    cols = [k for k, _ in SORT_KEYS]
    keys = pa.concat_tables([t.select(cols) for t in tables])
    dataset = keys.column("dataset_id").to_numpy().astype(np.int64)
    fan = pc.equal(keys.column("role"), "fan").to_numpy(zero_copy_only=False)
    hashes = keys.column("hash").to_numpy()
    group = dataset * 2 + fan
    survivors = []
    for g in np.unique(group):
        idx = np.flatnonzero(group == g)
        n = ROLES["fan"] if g % 2 else ROLES["frame"]
        if len(idx) > n:
            idx = idx[hashes[idx] <= np.partition(hashes[idx], n - 1)[n - 1]]
        survivors.append(idx)
    rows = np.sort(np.concatenate(survivors))
    sub = keys.take(pa.array(rows))
    order = rows[pc.sort_indices(sub, sort_keys=SORT_KEYS).to_numpy().astype(np.int64)]
    dataset, fan = dataset[order], fan[order]
    new = np.ones(len(order), bool)
    new[1:] = (dataset[1:] != dataset[:-1]) | (fan[1:] != fan[:-1])
    start = np.maximum.accumulate(np.where(new, np.arange(len(order)), 0))
    kept = np.sort(order[(np.arange(len(order)) - start) < np.where(fan, ROLES["fan"], ROLES["frame"])])
    offsets = np.cumsum([0] + [t.num_rows for t in tables])
    which = np.searchsorted(offsets, kept, side="right") - 1
    taken = [tables[i].take(pa.array(kept[which == i] - offsets[i])) for i in np.unique(which)]
    return _gallery_only_first(pa.concat_tables(taken).sort_by(SORT_KEYS).combine_chunks())


GALLERY_COLUMNS = ("traj_norm", "goal_xy_m", "goal_source", "speed_mps", "context_stride", "context")


def _gallery_only_first(table: pa.Table) -> pa.Table:
    """``table`` (in :data:`SORT_KEYS` order) with the gallery columns null past the first
    GALLERY_CANDIDATES frame rows per dataset: each source keeps them for its own first rows, so
    merged, only the overall first keep them, as in the partial of all the sources at once."""
    frame = pc.equal(table.column("role"), "frame").to_numpy(zero_copy_only=False)
    dataset = table.column("dataset_id").to_numpy()
    rank = np.zeros(table.num_rows, np.int64)
    for d in np.unique(dataset[frame]):
        at = np.flatnonzero(frame & (dataset == d))
        rank[at] = np.arange(len(at))
    drop = frame & (rank >= GALLERY_CANDIDATES)
    if not drop.any():
        return table
    keep = pa.array(~drop)
    for name in GALLERY_COLUMNS:
        i = table.schema.get_field_index(name)
        column = table.column(name)
        table = table.set_column(i, table.schema.field(i), pc.if_else(keep, column, pa.nulls(len(column), column.type)))
    return table.combine_chunks()


def merge_partials(parts: Iterable[Partial]) -> Partial | None:
    """The partial of all ``parts`` together (None for none): associative and order-independent,
    equal to the partial of their episodes at once (module docstring), without ``files``."""
    parts = list(parts)
    if not parts:
        return None
    return Partial(_merge_stats([p.stats for p in parts]), _keep_smallest([p.candidates for p in parts]))


# --- files --------------------------------------------------------------------------------------


def _encoded(value):
    """``value`` with every integer array as {"<i2" | "<i4" | "<i8": base64 of its little-endian
    bytes} (parsing one string is far cheaper than parsing as many JSON numbers)."""
    if isinstance(value, dict):
        return {k: _encoded(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_encoded(v) for v in value]
    if isinstance(value, np.ndarray):
        # the narrowest little-endian integer type that holds every value: small counts stay short
        lo, hi = (int(value.min()), int(value.max())) if len(value) else (0, 0)
        code = next(c for c in ("<i2", "<i4", "<i8") if np.iinfo(c).min <= lo and hi <= np.iinfo(c).max)
        return {code: base64.b64encode(value.astype(code).tobytes()).decode()}
    return value


def _array(obj: dict) -> np.ndarray:
    ((code, text),) = obj.items()
    if code not in ("<i2", "<i4", "<i8"):
        raise ValueError(f"not an encoded integer array: {code!r}")
    return np.frombuffer(base64.b64decode(text), code).astype(np.int64)


def _decoded(stats: dict) -> dict:
    """``stats`` as parsed, its encoded arrays (where :func:`source_partial` puts them) decoded."""
    for entry in stats["datasets"].values():
        entry["hist"] = {q: _array(v) for q, v in entry["hist"].items()}
        entry["sketch"] = {q: [_array(b), _array(c)] for q, (b, c) in entry["sketch"].items()}
        if "anchor_ids" in entry:
            entry["anchor_ids"] = [_array(x) for x in entry["anchor_ids"]]
    return stats


def _json(data) -> bytes:
    return json.dumps(_encoded(data), sort_keys=True, separators=(",", ":")).encode()


def partial_bytes(part: Partial) -> bytes:
    """The partial as an Arrow IPC stream (uncompressed, one record batch; a stream holds its schema
    once, a file twice), the stats document and the files in the schema metadata: the same
    partial gives the same bytes."""
    meta = {META_KEY: _json(part.stats), FILES_KEY: _json([list(f) for f in part.files])}
    table = part.candidates.replace_schema_metadata(meta).combine_chunks()
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        if table.num_rows:
            writer.write_table(table, max_chunksize=max(1, table.num_rows))
    return sink.getvalue().to_pybytes()


def write_partial(part: Partial, path: Path) -> None:
    write_bytes_atomic(partial_bytes(part), Path(path))


def _from_ipc(source, where) -> Partial:
    """The partial in the IPC stream ``source`` (a buffer or a memory map: zero-copy)."""
    try:
        table = pa.ipc.open_stream(source).read_all()
        meta = table.schema.metadata
        stats, files = _decoded(json.loads(meta[META_KEY])), json.loads(meta[FILES_KEY])
        table = table.replace_schema_metadata(None)
    except (pa.ArrowInvalid, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where}: not a report partial ({exc})") from exc
    return Partial(stats, table, tuple((str(p), int(n)) for p, n in files))


def read_partial(path: Path) -> Partial:
    """A partial written by :func:`write_partial` (read into memory); ValueError naming the file
    when it is not one."""
    return _from_ipc(pa.py_buffer(Path(path).read_bytes()), path)


def _mapped(path: Path) -> tuple[pa.MemoryMappedFile, Partial]:
    mapped = pa.memory_map(str(path))
    try:
        return mapped, _from_ipc(mapped, path)
    except BaseException:
        mapped.close()
        raise


def merge_files(paths: Sequence[Path], batch: int = 512) -> Partial | None:
    """:func:`merge_partials` of the partial files ``paths``, ``batch`` files at a time: each batch
    memory-mapped (the candidates' JPEGs are read only for the rows kept), its statistics merged
    and its row lists set aside, then sorted once at the end. Memory holds one batch, the kept
    candidates and the row lists."""
    if not paths:
        return None
    merged: Partial | None = None
    rows: dict[str, list] = {k: [] for k in LISTS}
    for i in range(0, len(paths), batch):
        loaded = [_mapped(p) for p in paths[i : i + batch]]
        maps, parts = [m for m, _ in loaded], [p for _, p in loaded]
        try:
            for p in parts:
                for k in LISTS:
                    rows[k].extend(p.stats[k])
            stripped = [dict(p.stats, **dict.fromkeys(LISTS, [])) for p in parts]
            ahead = [merged] if merged is not None else []
            merged = Partial(
                _merge_stats([m.stats for m in ahead] + stripped),
                _keep_smallest([m.candidates for m in ahead] + [p.candidates for p in parts]),
            )
        finally:
            for m in maps:
                m.close()
    rows["episodes"].sort(key=lambda r: r[0])
    for k in ("spans", "days", "pair_views"):
        rows[k].sort()
    assert merged is not None  # paths is not empty
    return Partial({**merged.stats, **rows}, merged.candidates)


# --- the report's tables from a merged partial ---------------------------------------------------


def quantile_from_sketch(
    bins: Sequence[int], counts: Sequence[int], width: float, q: float, lo: float, hi: float
) -> float:
    """The p-quantile of the sketch: the midpoint of the bin holding the element floor(q·(n-1))
    (0-based, ascending), clamped to [lo, hi] (the exact min and max): within width / 2."""
    cum = np.cumsum(np.asarray(counts, np.int64))
    rank = int(np.floor(q * (cum[-1] - 1)))
    k = int(np.asarray(bins)[np.searchsorted(cum, rank, side="right")])
    return float(min(max((k + 0.5) * width, lo), hi))


def datasets_with(parts: Partial, key: str, name: str) -> list[tuple[int, dict]]:
    """(dataset_id, its entry) of the datasets whose ``key`` section holds ``name``, by id."""
    return [(int(d), v) for d, v in parts.stats["datasets"].items() if name in v.get(key, {})]


def write_source_partial(
    root: Path, dataset: str, source: str, episodes: Sequence[Mapping], min_takeover_s: float
) -> str:
    """Compute and write the partial of one source of the build (its views from
    ``video/<source>/views.json`` when present); returns its path relative to ``root``."""
    views_doc = rd.read_json(root, layout.VIDEO_VIEWS.format(source=layout.source_slug(dataset, source))) or {}
    rel = partial_path(dataset, source)
    write_partial(source_partial(root, episodes, views_doc.get("episodes", {}), min_takeover_s), root / rel)
    return rel


def _named(df: pl.DataFrame, names: rd.Names) -> pl.DataFrame:
    return df.with_columns(rd.name_expr("dataset_id", names.datasets, "dataset"))


def histogram_table(parts: Partial, quantity: str, spec: rd.BinSpec, names: rd.Names) -> pl.DataFrame | None:
    """As the report's histograms: dataset, bin, lo, hi, count, share, for every dataset with a
    finite value of ``quantity``; None when no dataset has one."""
    rows = [(d, np.asarray(e["hist"][quantity], np.int64)) for d, e in datasets_with(parts, "hist", quantity)]
    rows = [(d, c) for d, c in rows if c.sum()]
    if not rows:
        return None
    grid = spec.grid()
    frames = [
        grid.with_columns(
            pl.lit(d, pl.Int16).alias("dataset_id"),
            pl.Series("count", c, pl.Int64),
            pl.Series("share", c / c.sum(), pl.Float64),
        )
        for d, c in sorted(rows, key=lambda r: r[0])
    ]
    return _named(pl.concat(frames), names).select("dataset", "bin", "lo", "hi", "count", "share")


def _has(parts: Partial, count: str) -> list[tuple[int, dict]]:
    return sorted((int(d), e) for d, e in parts.stats["datasets"].items() if e["counts"][count] > 0)


def moments_table(parts: Partial, quantities: tuple[str, ...], basis: str, names: rd.Names) -> pl.DataFrame:
    """As the motion stats (dataset, quantity, n, mean, min, max; by quantity then
    dataset) over the datasets with rows of ``basis`` (a count: "valid_ticks" or "samples")."""
    rows = []
    for q in sorted(quantities):
        for d, e in _has(parts, basis):
            n, total, lo, hi = e["moments"].get(q, [0, 0, None, None])
            mean = total / MICRO / n if n else None
            rows.append({"dataset_id": d, "quantity": q, "n": n, "mean": mean, "min": lo, "max": hi})
    schema = {"dataset_id": pl.Int16, "quantity": pl.String, "n": pl.Int64, "mean": pl.Float64, "min": pl.Float64,
              "max": pl.Float64}  # fmt: skip
    return _named(pl.DataFrame(rows, schema=schema), names).select("dataset", "quantity", "n", "mean", "min", "max")


def behaviour_table(parts: Partial, names: rd.Names) -> pl.DataFrame | None:
    """As the behaviour table: per dataset with samples, the samples and flag shares, and
    stopped_tick_share (null without valid ticks)."""
    if not parts.stats["inputs"]["samples"]:
        return None
    rows = []
    for d, e in _has(parts, "samples"):
        c = e["counts"]
        rows.append(
            {
                "dataset_id": d,
                "samples": c["samples"],
                **{f"{f}_share": c[f] / c["samples"] for f in FLAGS},
                "stopped_tick_share": c["stopped_ticks"] / c["valid_ticks"] if c["valid_ticks"] else None,
            }
        )
    schema = {"dataset_id": pl.Int16, "samples": pl.Int64, **{f"{f}_share": pl.Float64 for f in FLAGS},
              "stopped_tick_share": pl.Float64}  # fmt: skip
    cols = ("dataset", "samples", *[f"{f}_share" for f in FLAGS], "stopped_tick_share")
    return _named(pl.DataFrame(rows, schema=schema), names).select(cols)


def quantiles_table(
    parts: Partial, quantity: str, basis: str, names: rd.Names, qs: tuple[float, ...] = (0.5, 0.9, 0.99)
) -> pl.DataFrame:
    """As the quantile tables (dataset, n, p50, p90, p99, max) from the sketch (module
    docstring: within half a sketch bin), over the datasets with rows of ``basis`` ("framed": a
    finite frame offset)."""
    width = SKETCH_WIDTHS[quantity]
    rows = []
    for d, e in sorted((int(d), e) for d, e in parts.stats["datasets"].items()):
        n, _, lo, hi = e["moments"].get(quantity, [0, 0, None, None])
        if (basis == "framed" and not n) or (basis != "framed" and not e["counts"][basis]):
            continue
        sketch = e["sketch"].get(quantity)
        ps = {
            f"p{round(q * 100)}": quantile_from_sketch(sketch[0], sketch[1], width, q, lo, hi) if n else None
            for q in qs
        }
        rows.append({"dataset_id": d, "n": n, **ps, "max": hi})
    schema = {
        "dataset_id": pl.Int16,
        "n": pl.Int64,
        **{f"p{round(q * 100)}": pl.Float64 for q in qs},
        "max": pl.Float64,
    }
    return _named(pl.DataFrame(rows, schema=schema), names).select(
        "dataset", "n", *(f"p{round(q * 100)}" for q in qs), "max"
    )


def goal_share_table(parts: Partial, names: rd.Names) -> pl.DataFrame:
    """As the goal-source table: dataset, samples, gps_goals, gps_goal_share."""
    rows = [
        {"dataset_id": d, "samples": e["counts"]["samples"], "gps_goals": e["counts"]["gps_goals"]}
        for d, e in _has(parts, "samples")
    ]
    df = pl.DataFrame(rows, schema={"dataset_id": pl.Int16, "samples": pl.Int64, "gps_goals": pl.Int64})
    return (
        _named(df, names)
        .with_columns((pl.col("gps_goals") / pl.col("samples")).alias("gps_goal_share"))
        .select("dataset", "samples", "gps_goals", "gps_goal_share")
    )


def candidates(parts: Partial, role: str) -> pl.DataFrame:
    """The kept candidates of ``role``, in hash order per dataset (dataset_id ascending)."""
    df = pl.from_arrow(parts.candidates.filter(pc.equal(parts.candidates.column("role"), role)))
    assert isinstance(df, pl.DataFrame)  # from a Table
    return df


def views_table(parts: Partial, names: rd.Names) -> pl.DataFrame | None:
    """As the frames-per-view table: dataset, view_id, width, height, frames."""
    if not parts.stats["inputs"]["frames"]:
        return None
    rows = [
        {"dataset_id": int(d), "view_id": v, "width": w, "height": h, "frames": n}
        for d, e in parts.stats["datasets"].items()
        for v, w, h, n in e.get("views", [])
    ]
    schema = {"dataset_id": pl.Int16, "view_id": pl.String, "width": pl.Int64, "height": pl.Int64, "frames": pl.Int64}
    df = pl.DataFrame(rows, schema=schema).sort(["dataset_id", "view_id", "width", "height"])
    return _named(df, names).select("dataset", "view_id", "width", "height", "frames")


def coverage_table(parts: Partial, names: rd.Names) -> pl.DataFrame:
    """Per dataset whose views.json records a coverage: its episodes with one, their mean and
    least coverage (share of view pixels that see the source image) and those below 100 %."""
    rows = [
        {
            "dataset_id": d,
            "episodes": e["counts"]["view_episodes"],
            "mean_coverage": e["moments"]["view_coverage"][1] / MICRO / e["counts"]["view_episodes"],
            "min_coverage": e["moments"]["view_coverage"][2],
            "partial_view_episodes": e["counts"]["partial_view_episodes"],
        }
        for d, e in _has(parts, "view_episodes")
    ]
    schema = {"dataset_id": pl.Int16, "episodes": pl.Int64, "mean_coverage": pl.Float64, "min_coverage": pl.Float64,
              "partial_view_episodes": pl.Int64}  # fmt: skip
    return _named(pl.DataFrame(rows, schema=schema), names).select("dataset", *list(schema)[1:])


def spans_table(parts: Partial, episodes: pl.DataFrame) -> pl.DataFrame | None:
    """As :func:`fleetdata.pipeline.report.data.intervention_spans`; None when no source had a timeline."""
    if not parts.stats["inputs"]["timeline"]:
        return None
    rows = parts.stats["spans"]
    spans = pl.DataFrame(
        {
            "episode_id": [r[0] for r in rows],
            "start_tick": [r[1] for r in rows],
            "end_tick": [r[2] for r in rows],
            "kind": [r[3] for r in rows],
        },
        schema={"episode_id": pl.String, "start_tick": pl.Int32, "end_tick": pl.Int32, "kind": pl.String},
    ).with_columns(((pl.col("end_tick") - pl.col("start_tick") + 1) / rd.TICK_HZ).alias("duration_s"))
    meta = episodes.select("episode_id", "dataset", "robot_instance")
    return (
        spans.join(meta, on="episode_id", how="left")
        .select("episode_id", "dataset", "robot_instance", "start_tick", "end_tick", "duration_s", "kind")
        .sort(["episode_id", "start_tick"])
    )


def days_table(parts: Partial) -> pl.DataFrame:
    """As :func:`fleetdata.pipeline.report.deployment.episode_days`: episode_id, day and the integer sums."""
    rows = parts.stats["days"]
    schema = {"episode_id": pl.String, "day": pl.String} | dict.fromkeys(dm.SUMS, pl.Int64)
    return pl.DataFrame(rows, schema=schema, orient="row").sort("episode_id", "day")


def anchor_usage_table(parts: Partial, names: rd.Names) -> pl.DataFrame | None:
    """Samples per (dataset, anchor_id) from the samples' anchor_id counts; None without any."""
    rows = [
        {"dataset_id": d, "anchor_id": a, "count": n}
        for d, e in datasets_with(parts, "counts", "samples")
        for a, n in zip(*(np.asarray(x).tolist() for x in e.get("anchor_ids", [[], []])))  # none: no samples
    ]
    if not rows:
        return None
    df = pl.DataFrame(rows, schema={"dataset_id": pl.Int16, "anchor_id": pl.Int64, "count": pl.Int64})
    return _named(df, names).sort(["anchor_id", "dataset_id"]).select("dataset", "anchor_id", "count")


def episode_table(root: Path, names: rd.Names, parts: Partial | None) -> pl.DataFrame | None:
    """As :func:`fleetdata.pipeline.report.data.per_episode`, the frames / samples rows from the partials (null when no
    source had that input, 0 for an episode without rows)."""
    scanned = rd.scan(root, rd.EPISODES)
    if scanned is None:
        return None
    cols = ("episode_id", "dataset_id", "embodiment_id", "robot_instance", "split", "duration_s", "n_ticks",
            "has_control_mode")  # fmt: skip
    eps = rd.collect(scanned.select(*cols))
    rows = parts.stats["episodes"] if parts is not None else []
    counts = pl.DataFrame(rows, schema={"episode_id": pl.String, "frames": pl.Int64, "samples": pl.Int64}, orient="row")
    eps = eps.join(counts, on="episode_id", how="left")
    inputs = parts.stats["inputs"] if parts is not None else {}
    eps = eps.with_columns(
        *(pl.col(c).fill_null(0) if inputs.get(c) else pl.lit(None, pl.Int64).alias(c) for c in ("frames", "samples"))
    )
    eps = eps.with_columns(
        rd.name_expr("dataset_id", names.datasets, "dataset"),
        rd.name_expr("embodiment_id", names.embodiments, "embodiment"),
    )
    return eps.sort("episode_id")


# --- finding a build's partials ------------------------------------------------------------------


def _fresh(root: Path, part: Partial, episode_ids: list[str], min_takeover_s: float) -> bool:
    """Whether a partial read from the build still describes its source's files: same version and
    takeover threshold, same episodes, and exactly the files it read, at the sizes it read."""
    stats = part.stats
    if stats.get("version") != STAGE_VERSION or stats.get("min_takeover_s") != float(min_takeover_s):
        return False
    if [r[0] for r in stats["episodes"]] != episode_ids:
        return False
    listed = dict(part.files)
    for e in episode_ids:
        for template in (layout.TIMELINE, layout.SAMPLES, layout.FRAMES):
            rel = template.format(episode_id=e)
            path = root / rel
            if path.is_file() != (rel in listed) or (rel in listed and path.stat().st_size != listed[rel]):
                return False
    return True


def build_partials(root: Path, min_takeover_s: float, paths: Sequence[str] | None = None) -> Partial | None:
    """The merged partial of the build's sources. ``paths``: the partials to merge (the build
    DAG's report_parts artefacts, made from exactly the build's files); None (a standalone report):
    each source of episodes.parquet by its layout path, used where :func:`_fresh`, else computed
    from the build's files on the fly (same function, nothing written)."""
    root = Path(root)
    if paths is not None:
        return merge_files([root / p for p in paths])
    eps = rd.read_parquet_rows(root, rd.EPISODES, ["episode_id", "dataset", "dataset_id", "source", "has_control_mode"])
    if eps is None:
        return None
    by_source: dict[tuple[str, str], list[dict]] = {}
    for e in eps:
        by_source.setdefault((e["dataset"], e["source"]), []).append(e)
    stored, computed = [], []
    for (dataset, source), rows in sorted(by_source.items()):
        path = root / partial_path(dataset, source)
        ids = sorted(r["episode_id"] for r in rows)
        if path.is_file():
            try:
                part = read_partial(path)
                if _fresh(root, part, ids, min_takeover_s):
                    stored.append(path)
                    continue
            except ValueError:
                pass  # unreadable: computed below
        views = rd.read_json(root, layout.VIDEO_VIEWS.format(source=layout.source_slug(dataset, source))) or {}
        computed.append(source_partial(root, rows, views.get("episodes", {}), min_takeover_s))
    merged = merge_files(stored)
    return merge_partials([merged, *computed] if merged is not None else computed)
