"""Report stage: what is in a build, at a glance, as ``report/index.html`` with PNG plots, the
numbers behind each plot as CSV beside it, and ``summary.json`` for scripts.

``build_report(build_dir, out_dir=None, progress=False) -> dict`` merges the sources' report
partials (:mod:`fleetdata.pipeline.report.partials`: every per-tick and per-sample statistic, and
the frames it shows, so it opens no timeline, sample or frame file; its cost grows with the number
of sources, not of frames), reads the build's small tables (queries in
:mod:`fleetdata.pipeline.report.data`), draws the plots (:mod:`fleetdata.pipeline.report.plots`,
matplotlib Agg, no global state) and writes the page (:mod:`fleetdata.pipeline.report.page`).
Sections, in order:

1. volume: hours, episodes, ticks, frames, samples per dataset / embodiment / robot / split
2. motion: histograms of speed, yaw rate, 4 s path length and curvature per dataset; behaviour shares
3. sync: frame offsets of the ticks, GPS-goal share and the goals' fit residuals per dataset
4. trajectories: a fan of sampled 4 s trajectories per dataset
5. anchors: the K anchors in metres (every dataset's scale) and their usage
6. normalisation: scales, extents and clip rates (stats/normalization.json)
7. quarantine: rows by reason and by source
8. interventions: human takeovers from the timelines' control mode; what preferences/ holds
9. frames: frames per view and a contact sheet of undistorted frames per dataset
10. gallery: seeded samples with their future trajectory drawn on the frame, the anchors in metres,
    intervention pairs with the plan and the human's correction (:mod:`fleetdata.pipeline.report.gallery`)

A section whose inputs are absent says "not in this build" and picks them up once they exist.
Output is deterministic (same build, same bytes: sorted queries, no timestamps, PNGs without
software metadata) and every file is written atomically; files of a previous report that this one
no longer makes (listed in its summary.json) are removed. The returned dict is also written as
``summary.json``: build metadata, which inputs were present, each section's key numbers and the
list of files.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import polars as pl
from tqdm import tqdm

from fleetdata.pipeline.labels.stage import LabelConfig
from fleetdata.pipeline.report import data as rd
from fleetdata.pipeline.report import deployment as dm
from fleetdata.pipeline.report import gallery
from fleetdata.pipeline.report import partials as rpt
from fleetdata.pipeline.report import plots as rp
from fleetdata.pipeline.report.page import Data, Plot, Section, Table, absent, render_page
from fleetdata.pipeline.video.stage import VideoConfig
from fleetdata.schemas.interventions import GLITCH, TAKEOVER
from fleetdata.schemas.registry import Registry, recorded_registry
from fleetdata.schemas.tables import QUARANTINE_REASONS, SPLITS, TICK_HZ
from fleetdata.schemas.trajectory import traj_in_metres
from fleetdata.storage.atomic import write_bytes_atomic, write_json_atomic

# 2: the sync and goals section; 3: IR / NIR tables; 4: the gallery; 5: exact IR/NIR sums; 6: from
# per-source partials: quantiles from a sketch (within half a bin), means of micro-unit sums (within
# 5e-7), fan, contact-sheet and gallery picks by seeded hash of (episode_id, tick)
# 7: fleetdata and schema versions in the build's report too; why each input is not in the build;
# sentences instead of empty plots; per-dataset splits and view coverage; gallery goal, anchor, speed, context
STAGE_VERSION = "7"
FAN_SAMPLES_PER_DATASET = rpt.FAN_CANDIDATES
CONTACT_FRAMES_PER_DATASET = rpt.FRAME_CANDIDATES


@dataclass(frozen=True)
class Context:
    """What every section reads: the build root, registry names, dataset colours, and the
    per-episode and behaviour tables several sections share (None when not in the build), and the
    merged partial of the build's sources (:mod:`fleetdata.pipeline.report.partials`; None without
    episodes)."""

    root: Path
    names: rd.Names
    colours: dict
    episodes: pl.DataFrame | None
    behaviour: pl.DataFrame | None
    manifest: dict
    parts: rpt.Partial | None = None


def _rows(df: pl.DataFrame | None) -> list[dict] | None:
    return None if df is None else df.to_dicts()


# --- sections -----------------------------------------------------------------------------------


def volume_section(ctx: Context) -> Section:
    """Hours, episodes, ticks, frames and samples per dataset, embodiment, robot instance, split."""
    title = "Volume: hours, episodes, frames and samples"
    if ctx.episodes is None:
        return absent("volume", title, "How much data each dataset, embodiment, robot and split holds.", [rd.EPISODES])
    if ctx.episodes.height == 0:
        return Section("volume", title, "This build has no episodes.", summary={"present": True, "episodes": 0})
    tables = {key: rd.volume_by(ctx.episodes, key) for key in rd.GROUP_KEYS}
    splits = split_table(ctx.episodes)
    no_train = splits.filter(pl.col("train") == 0)
    norm = rd.normalization_table(ctx.root, {})
    scales = {r["dataset"]: r for r in norm.iter_rows(named=True)} if norm is not None else {}
    notes = tuple(no_train_note(r, scales.get(r["dataset"])) for r in no_train.iter_rows(named=True))
    missing = [
        p
        for p, col in ((rd.FRAMES, "frames"), (rd.SAMPLES, "samples"))
        if ctx.episodes[col].null_count() == ctx.episodes.height
    ]
    intro = (
        "Hours are episode durations (20 Hz ticks / 20); frames are rows of frames/ (one undistorted "
        "352x128 JPEG per tick that has a source frame); samples are rows of samples/ (one per tick with "
        "full context and horizon). Columns of inputs not in this build are empty."
    )
    plot = Plot(
        "hours",
        rp.volume_figure(tables),
        "Hours per dataset, embodiment, robot instance and split; bars are labelled with the episode count.",
        "bar charts of hours per grouping",
        tuple(f"by_{k}" for k in tables),
    )
    split_caption = (
        "Episodes per dataset and split (splits are by episode hash, or as the spec names them); a dataset "
        "without train episodes gets no anchors, no data-derived scale and no train shards."
    )
    return Section(
        "volume",
        title,
        intro,
        (plot,),
        (
            *(Table(f"by_{k}", f"Per {k.replace('_', ' ')}.", t) for k, t in tables.items()),
            Table("splits", split_caption, splits),
        ),
        summary={
            "present": True,
            "total": rd.volume_total(ctx.episodes),
            **{f"by_{k}": t.to_dicts() for k, t in tables.items()},
            "splits": splits.to_dicts(),
            "no_train": no_train["dataset"].to_list(),
        },
        missing=tuple(missing),
        notes=notes,
    )


def split_table(episodes: pl.DataFrame) -> pl.DataFrame:
    """Per dataset (by registry id): its episodes in each split of :data:`SPLITS` (0 where none)."""
    counts = {(d, sp): n for d, sp, n in episodes.group_by("dataset", "split").agg(pl.len()).iter_rows()}
    order = episodes.select("dataset_id", "dataset").unique().sort("dataset_id")["dataset"].to_list()
    return pl.DataFrame(
        [{"dataset": d, **{sp: counts.get((d, sp), 0) for sp in SPLITS}} for d in order],
        schema={"dataset": pl.String, **dict.fromkeys(SPLITS, pl.Int64)},
    )


SCALE_SOURCES = {
    "embodiment_reach": "its embodiment's top speed times the 4 s horizon",
    "config": "datasets.yaml (scale_m)",
}


def no_train_note(row: dict, scale: dict | None) -> str:
    """What a dataset without train episodes (``row`` of :func:`split_table`) means for the build;
    ``scale``: its row of the normalisation table (None without stats/normalization.json)."""
    held = ", ".join(f"{row[sp]} {sp}" for sp in SPLITS if row[sp])
    if scale is None or scale.get("scale_m") is None:
        scaled = "its normalisation scale is not data-derived (no train targets)"
    elif scale.get("scale_source") == "data":
        scaled = f"its normalisation scale ({scale['scale_m']:.3g} m) is frozen from an earlier build's data"
    else:
        named = str(scale.get("scale_source"))
        source = SCALE_SOURCES.get(named, named)
        scaled = f"its normalisation scale {scale['scale_m']:.3g} m comes from {source}, not from its data"
    return (
        f"{row['dataset']} has no train episode (its episodes: {held}): no anchor is fitted on its samples, "
        f"{scaled}, and it has no train shards. Give its sources a split in the spec to change that."
    )


def motion_section(ctx: Context) -> Section:
    """Speed, yaw-rate, path-length and curvature histograms per dataset, plus behaviour shares."""
    title = "Motion: speeds, turns and stops"
    inputs = ctx.parts.stats["inputs"] if ctx.parts is not None else {}
    ticks, samples = inputs.get("timeline", False), inputs.get("samples", False)
    if not ticks and not samples:
        return absent(
            "motion",
            title,
            "Distributions of speed, yaw rate, 4 s path length and curvature.",
            [rd.TIMELINE, rd.SAMPLES],
        )
    assert ctx.parts is not None  # the inputs are its
    sources = {"speed_mps": ticks, "yaw_rate_radps": ticks, "path_length_4s_m": samples, "curvature_radpm": samples}
    drawn = {q: rpt.histogram_table(ctx.parts, q, rd.HISTOGRAMS[q], ctx.names) for q, have in sources.items() if have}
    hists = {q: h for q, h in drawn.items() if h is not None}
    stats = pl.concat(
        [
            rpt.moments_table(ctx.parts, qs, basis, ctx.names)
            for have, qs, basis in (
                (ticks, ("speed_mps", "yaw_rate_radps"), "valid_ticks"),
                (samples, ("path_length_4s_m", "curvature_radpm"), "samples"),
            )
            if have
        ]
    )
    intro = (
        f"Speed and yaw rate over valid 20 Hz timeline ticks; 4 s path length is the polyline length from the "
        f"robot through the 20 future waypoints of each sample; curvature is the heading change over those "
        f"4 s divided by the path length, for samples moving at least {rd.CURVATURE_MIN_PATH_M} m. "
        f"Histogram bins are fixed (see the CSVs); values beyond the range count in the outermost bins."
    )
    plots, notes = [], []
    if hists:
        plots.append(
            Plot(
                "histograms",
                rp.histograms_figure(hists, ctx.colours),
                "Share of each dataset's values per bin (each dataset sums to 1).",
                "histograms of speed, yaw rate, path length and curvature",
                tuple(f"hist_{q}" for q in hists),
            )
        )
    else:
        notes.append("No valid tick or sample holds a finite speed, yaw rate or path: no histogram to draw.")
    tables = [Table("stats", "Per dataset and quantity: count, mean (within 5e-7), min and max.", stats)]
    if ctx.behaviour is not None and ctx.behaviour.height == 0:
        notes.append("No samples: no behaviour shares to draw.")
    elif ctx.behaviour is not None:
        plots.append(
            Plot(
                "behaviour_bars",
                rp.behaviour_figure(ctx.behaviour, ctx.colours),
                f"Share of samples flagged stationary, reversing, near an intervention (one starts within "
                f"the horizon) or clipped by normalisation; stopped ticks: valid ticks slower than "
                f"{rd.STOP_SPEED_MPS} m/s.",
                "bars of behaviour shares per dataset",
                ("behaviour",),
            )
        )
        tables.append(Table("behaviour", "Behaviour shares per dataset.", ctx.behaviour))
    bins = {q: {"lo": s.lo, "width": s.width, "n": s.n} for q, s in rd.HISTOGRAMS.items() if q in hists}
    missing = [p for p, have in ((rd.TIMELINE, ticks), (rd.SAMPLES, samples)) if not have]
    return Section(
        "motion",
        title,
        intro,
        tuple(plots),
        tuple(tables),
        tuple(Data(f"hist_{q}", h) for q, h in hists.items()),
        {"present": True, "stats": stats.to_dicts(), "behaviour": _rows(ctx.behaviour), "bins": bins},
        tuple(missing),
        tuple(notes),
    )


def fan_section(ctx: Context) -> Section:
    """A fan of sampled 4 s future trajectories per dataset, in metres."""
    title = "Trajectories: a fan per dataset"
    intro = (
        f"{FAN_SAMPLES_PER_DATASET} samples per dataset (those of smallest seeded hash of episode and tick); each "
        f"line is the "
        f"4 s future (20 waypoints at 5 Hz) in the robot frame at t, drawn from above (forward up, left left)."
    )
    if ctx.episodes is None or ctx.episodes["samples"].null_count() == ctx.episodes.height:
        return absent("trajectories", title, intro, [rd.SAMPLES])
    per_dataset = {
        int(d): int(n)
        for d, n in ctx.episodes.group_by("dataset_id").agg(pl.col("samples").sum()).sort("dataset_id").iter_rows()
        if n
    }
    if not per_dataset:
        return Section(
            "trajectories", title, intro + " This build has no samples.", summary={"present": True, "samples_drawn": {}}
        )
    assert ctx.parts is not None  # the partial of the episodes
    picked = rpt.candidates(ctx.parts, "fan").sort(["dataset_id", "episode_id", "tick"])
    fans, rows = {}, []
    for (dataset_id,), part in picked.group_by("dataset_id", maintain_order=True):
        name = ctx.names.dataset(dataset_id)
        traj = np.asarray(part["traj_m"].to_numpy(), np.float64).reshape(part.height, -1, 3)
        fans[name] = traj
        rows.append(
            pl.DataFrame(
                {
                    "dataset": name,
                    "episode_id": np.repeat(part["episode_id"].to_numpy(), traj.shape[1]),
                    "tick": np.repeat(part["tick"].to_numpy(), traj.shape[1]),
                    "waypoint": np.tile(np.arange(1, traj.shape[1] + 1), part.height),
                    # float32, as stored: the CSV stays short and exact
                    "x_m": traj[:, :, 0].ravel().astype(np.float32),
                    "y_m": traj[:, :, 1].ravel().astype(np.float32),
                    "dyaw_rad": traj[:, :, 2].ravel().astype(np.float32),
                }
            )
        )
    plot = Plot(
        "fan",
        rp.fan_figure(fans, ctx.colours),
        "Sampled 4 s trajectories per dataset (metres).",
        "trajectory fans per dataset",
        ("fan_samples",),
    )
    return Section(
        "trajectories",
        title,
        intro,
        (plot,),
        (),
        (Data("fan_samples", pl.concat(rows)),),
        {"present": True, "samples_drawn": {k: len(v) for k, v in fans.items()}},
    )


def _usage_matrix(usage: pl.DataFrame, k: int) -> dict[str, np.ndarray]:
    """Per dataset (in table order), counts per anchor id 0..k-1."""
    lo, hi = usage.select(pl.col("anchor_id").min().alias("lo"), pl.col("anchor_id").max().alias("hi")).row(0)
    if hi >= k or lo < 0:
        raise ValueError(f"anchor ids {lo}..{hi} outside 0..{k - 1}")
    out: dict[str, np.ndarray] = {}
    for (dataset,), part in usage.sort(["dataset", "anchor_id"]).group_by("dataset", maintain_order=True):
        counts = np.zeros(k, np.int64)
        counts[part["anchor_id"].to_numpy()] = part["count"].to_numpy()
        out[dataset] = counts
    return out


def _total_usage(matrix: dict[str, np.ndarray]) -> np.ndarray:
    """Counts per anchor id over every dataset of a (non-empty) usage matrix."""
    return np.stack(list(matrix.values())).sum(axis=0)


def _evenness_table(matrix: dict[str, np.ndarray]) -> pl.DataFrame:
    rows = [{"dataset": "all", **rd.usage_evenness(_total_usage(matrix))}]
    rows += [{"dataset": d, **rd.usage_evenness(c)} for d, c in matrix.items()]
    return pl.DataFrame(rows)


def _anchor_meta_table(meta: dict) -> pl.DataFrame | None:
    """anchors.json's top-level scalar entries (parameters, quality numbers) as key / value."""
    rows = [
        {"key": k, "value": json.dumps(v)}
        for k, v in sorted(meta.items())
        if isinstance(v, (str, int, float, bool)) or v is None
    ]
    return pl.DataFrame(rows, schema={"key": pl.String, "value": pl.String}) if rows else None


def anchors_section(ctx: Context) -> Section:
    """The anchors drawn in metres at every dataset's scale, and how evenly they are used."""
    title = "Anchors: shapes and usage"
    anchors = rd.load_anchors(ctx.root)
    found = rd.anchor_usage(ctx.root, ctx.names)
    if found is None and ctx.parts is not None and (usage := rpt.anchor_usage_table(ctx.parts, ctx.names)) is not None:
        found = usage, rd.SAMPLES
    intro = (
        "The anchors are normalised trajectories (dx/s_d, dy/s_d, dθ/π) shared by every dataset; in metres an "
        "anchor is as long as the dataset's scale s_d makes it, so each is drawn once per dataset. Usage is "
        "the number of samples assigned to each anchor."
    )
    if anchors is None and found is None:
        return absent("anchors", title, intro, [rd.ANCHORS, rd.ASSIGNMENT])
    if anchors is not None:
        k = anchors.shape[0]
    else:
        assert found is not None  # one of the two is present (above)
        k = int(found[0].select(pl.col("anchor_id").max()).item()) + 1
    matrix = _usage_matrix(found[0], k) if found is not None else None
    plots, tables, data = [], [], []
    summary: dict = {"present": True, "anchors": k}
    if anchors is not None:
        scales = rd.dataset_scales(ctx.root)
        in_m = {d: traj_in_metres(anchors, s) for d, s in scales.items()} or {"normalised units": anchors}
        geometry = pl.concat(
            [
                pl.DataFrame(
                    {
                        "dataset": d,
                        "anchor_id": np.repeat(np.arange(k), a.shape[1]),
                        "waypoint": np.tile(np.arange(1, a.shape[1] + 1), k),
                        "x_m": a[:, :, 0].ravel(),
                        "y_m": a[:, :, 1].ravel(),
                        "dyaw_rad": a[:, :, 2].ravel(),
                    }
                )
                for d, a in in_m.items()
            ]
        )
        data.append(Data("geometry", geometry))
        total = _total_usage(matrix) if matrix is not None else None
        drawn_from = ("geometry", "usage") if matrix is not None else ("geometry",)
        plots.append(
            Plot(
                "grid",
                rp.anchors_grid_figure(in_m, total, ctx.colours),
                "Each anchor in metres at each dataset's scale (a colour per dataset; "
                + (
                    "no stats/normalization.json, so in normalised units"
                    if not scales
                    else ", ".join(f"{d}: s = {s:.3g} m" for d, s in scales.items())
                )
                + "); n is the samples assigned to it.",
                "grid of anchor trajectories",
                drawn_from,
            )
        )
        summary["scales_m"] = scales
    if matrix is not None:
        assert found is not None  # matrix is of its table
        usage = found[0]
        data.append(Data("usage", usage))
        plots.append(
            Plot(
                "usage_bars",
                rp.anchor_usage_figure(matrix, ctx.colours),
                f"Samples per anchor, stacked by dataset (from {found[1]}); the dashed line is even use.",
                "bar chart of samples per anchor",
                ("usage", "evenness"),
            )
        )
        evenness = _evenness_table(matrix)
        tables.append(
            Table(
                "evenness",
                "How evenly the anchors are used: unused anchors, min / max samples per "
                "anchor, max / mean, coefficient of variation and entropy / log K (1 = even).",
                evenness,
            )
        )
        summary.update(
            usage_source=found[1], evenness=evenness.to_dicts(), counts=[int(c) for c in _total_usage(matrix)]
        )
    meta = rd.read_json(ctx.root, rd.ANCHORS_META)
    meta_table = _anchor_meta_table(meta) if isinstance(meta, dict) else None
    if meta_table is not None:
        tables.append(Table("meta", "anchors/anchors.json (top-level values).", meta_table))
    missing = [
        p
        for p, have in (
            (rd.ANCHORS, anchors is not None),
            (f"{rd.ASSIGNMENT} (or samples.anchor_id)", matrix is not None),
        )
        if not have
    ]
    return Section("anchors", title, intro, tuple(plots), tuple(tables), tuple(data), summary, tuple(missing))


def sync_section(ctx: Context) -> Section:
    """How far each tick's frame is from the tick, and where the goals came from."""
    title = "Sync and goals: frame offsets, GPS goals and their fits"
    inputs = ctx.parts.stats["inputs"] if ctx.parts is not None else {}
    offsets, goals = inputs.get("timeline", False), inputs.get("samples", False)
    intro = (
        "Frame offset: |source frame time - tick time| over the timeline ticks that hold a frame (the grid of a "
        "camera at 20 Hz or faster is phase-aligned to it, so its offsets are its stamp jitter; a slower "
        "camera's frames are up to half its period off). GPS-goal share: samples whose goal is a GPS fix "
        "brought into odometry by a local fit (the rest are odometry goals); fit residual: that fit's RMS "
        "(goal_fit_rms_m). Episodes whose GPS could not be used are quarantine rows (gps_unusable). Quantiles "
        f"come from a mergeable sketch: within half a bin of the exact value (bins of "
        f"{rpt.SKETCH_WIDTHS['frame_offset_ms']} ms and {rpt.SKETCH_WIDTHS['goal_fit_rms_m']} m)."
    )
    if not offsets and not goals:
        return absent("sync", title, intro, [rd.TIMELINE, rd.SAMPLES])
    assert ctx.parts is not None  # the inputs are its
    parts = {"frame_offset_ms": offsets, "goal_fit_rms_m": goals}
    drawn = {
        q: rpt.histogram_table(ctx.parts, q, rd.SYNC_HISTOGRAMS[q], ctx.names) for q, have in parts.items() if have
    }
    hists = {q: h for q, h in drawn.items() if h is not None}
    tables = []
    summary: dict = {"present": True, "quantile_error_bound": {q: w / 2 for q, w in rpt.SKETCH_WIDTHS.items()}}
    if offsets:
        summary["frame_offset_ms"] = rpt.quantiles_table(ctx.parts, "frame_offset_ms", "framed", ctx.names)
        tables.append(Table("frame_offsets", "Per dataset: |frame offset| quantiles, ms.", summary["frame_offset_ms"]))
    if goals:
        summary["goals"] = rpt.goal_share_table(ctx.parts, ctx.names)
        summary["goal_fit_rms_m"] = rpt.quantiles_table(ctx.parts, "goal_fit_rms_m", "samples", ctx.names)
        tables += [
            Table("goal_sources", "Per dataset: samples and the share with a GPS goal.", summary["goals"]),
            Table("goal_fit_rms", "Per dataset: residual RMS of the GPS goals' fits, m.", summary["goal_fit_rms_m"]),
        ]
    plots: tuple[Plot, ...] = ()
    if hists:
        plots = (
            Plot(
                "sync_histograms",
                rp.histograms_figure(hists, ctx.colours),
                "Share of each dataset's ticks per 1 ms of frame offset, "
                "and of its GPS goals per 0.1 m of fit residual.",
                "histograms of frame offsets and goal fit residuals",
                tuple(f"hist_{q}" for q in hists),
            ),
        )
    notes = () if hists else ("No tick holds a frame and no sample a GPS goal: no histogram to draw.",)
    if hists and "goal_fit_rms_m" not in hists and goals:
        notes = ("No sample has a GPS goal: only the frame offsets are drawn.",)
    missing = [p for p, have in ((rd.TIMELINE, offsets), (rd.SAMPLES, goals)) if not have]
    return Section(
        "sync",
        title,
        intro,
        plots,
        tuple(tables),
        tuple(Data(f"hist_{q}", h) for q, h in hists.items()),
        {k: v.to_dicts() if isinstance(v, pl.DataFrame) else v for k, v in summary.items()},
        tuple(missing),
        notes,
    )


def normalization_section(ctx: Context) -> Section:
    """Per-dataset scales s_d, extents, and clip rates."""
    title = "Normalisation: scales and clip rates"
    intro = (
        "traj_norm = (dx/s_d, dy/s_d) clipped to [-1, 1] and dθ/π; s_d is a quantile of the 4 s extent "
        "(max over waypoints of max(|dx|, |dy|)) unless configured. Clip rate: share of targets with "
        "extent above s_d (stats/normalization.json); clipped samples: share of samples/ rows flagged clipped."
    )
    clipped = (
        {r["dataset"]: r["clipped_share"] for r in ctx.behaviour.iter_rows(named=True)}
        if ctx.behaviour is not None
        else {}
    )
    table = rd.normalization_table(ctx.root, clipped)
    if table is None or table.height == 0:
        return absent("normalisation", title, intro, [rd.NORMALIZATION])
    plot = Plot(
        "scale_bars",
        rp.normalization_figure(table, ctx.colours),
        "Scale s_d with the median and 99th percentile of the extent; clip rates per dataset.",
        "bar charts of scales and clip rates",
        ("scales",),
    )
    return Section(
        "normalisation",
        title,
        intro,
        (plot,),
        (Table("scales", "Per dataset.", table),),
        summary={"present": True, "datasets": table.to_dicts()},
    )


def quarantine_section(ctx: Context) -> Section:
    """Quarantined rows by stage and reason, and by source."""
    title = "Quarantine: what was rejected and why"
    intro = (
        "Every file or span a stage rejected, with its machine-readable reason; lost_s sums the rejected "
        "spans that have a time range."
    )
    tables = rd.quarantine_tables(ctx.root)
    if tables is None:
        return absent("quarantine", title, intro, [rd.QUARANTINE])
    by_reason, by_source = tables
    if by_reason.height == 0:
        return Section(
            "quarantine",
            title,
            intro + " Nothing was quarantined in this build.",
            summary={"present": True, "rows": 0, "by_reason": [], "by_source": []},
        )
    by_reason = by_reason.with_columns(
        pl.col("reason")
        .replace_strict(QUARANTINE_REASONS, default="(unknown reason)", return_dtype=pl.String)
        .alias("meaning")
    )
    plot = Plot(
        "counts",
        rp.quarantine_figure(by_reason, by_source),
        "Quarantined rows by stage and reason, and by source.",
        "bar charts of quarantined rows",
        ("by_reason", "by_source"),
    )
    return Section(
        "quarantine",
        title,
        intro,
        (plot,),
        (
            Table("by_reason", "By stage and reason.", by_reason),
            Table("by_source", "By source, stage and reason.", by_source),
        ),
        summary={
            "present": True,
            "rows": int(by_reason["rows"].sum()),
            "by_reason": by_reason.to_dicts(),
            "by_source": by_source.to_dicts(),
        },
    )


def min_takeover_s(manifest: dict) -> float:
    """The shortest manual run that counts as a takeover: the build's labels parameter, so the
    report counts what near_intervention flags (default: the labels stage's)."""
    params = manifest.get("params", {})
    return float((params.get("labels") or {}).get("min_intervention_s", LabelConfig().min_intervention_s))


def _preferences_parts(ctx: Context) -> tuple[list[Table], dict]:
    """Tables about preferences/ (what it holds, pairs per robot, skipped candidates) and their summary."""
    tables_in = rd.preference_tables(ctx.root)
    if tables_in is None:
        return [], {"present": False}
    tables = [Table("preferences", "Tables in preferences/ (rows from the Parquet footers).", tables_in)]
    pairs = rd.preference_pairs(ctx.root, ctx.names)
    if pairs is not None:
        tables.append(
            Table(
                "pairs",
                "Preference pairs per robot: pairs, share whose x+ and x- have different "
                "anchors, mean age of the policy's plan at takeover.",
                pairs,
            )
        )
    skips = rd.pair_skips(ctx.root)
    if skips is not None:
        tables.append(
            Table(
                "skips", "Pair candidates the preferences stage skipped, by reason (preferences/summary/*.json).", skips
            )
        )
    return tables, {"present": True, "tables": tables_in.to_dicts(), "pairs": _rows(pairs), "skipped": _rows(skips)}


def interventions_section(ctx: Context) -> Section:
    """Human interventions: manual control-mode runs in the timelines, the deployment metrics IR and
    NIR per robot and per UTC day (:mod:`fleetdata.pipeline.report.deployment`) and, when the
    preferences stage has run, its logged (debounced) interventions; what preferences/ holds."""
    title = "Interventions and preference pairs"
    min_s = min_takeover_s(ctx.manifest)
    intro = (
        f"From the timelines, an intervention (takeover) is a maximal run of consecutive 20 Hz ticks in manual "
        f"control mode, at least {min_s} s long and after a non-manual tick, as the labels stage counts them; "
        f"shorter runs are control-topic glitches, counted apart; duration: the run's length / 20 Hz. Logged "
        f"interventions are the preferences stage's interventions tables (debounced on the control-mode "
        f"topic's own stamps), without those already open when the log starts. Rates are per hour of the "
        f"episodes that record control mode. Deployment metrics over the ticks of known control mode: IR = "
        f"distance under takeover (takeover runs and runs open at the episode's start) / odometry distance "
        f"(each tick holds half the step from the previous tick and half the step to the next); NIR = "
        f"takeovers per km; days are UTC dates of the tick times (source header-stamp clock)."
    )
    spans = rpt.spans_table(ctx.parts, ctx.episodes) if ctx.parts is not None and ctx.episodes is not None else None
    logged = rd.logged_interventions(ctx.root, ctx.names)
    pref_tables, pref_summary = _preferences_parts(ctx)
    missing = [] if pref_summary["present"] else ["preferences/"]
    if spans is None:
        absent_inputs = [rd.EPISODES] if ctx.episodes is None else [rd.TIMELINE]
        return Section(
            "interventions",
            title,
            intro,
            tables=tuple(pref_tables),
            summary={"present": False, "preferences": pref_summary},
            missing=tuple(absent_inputs + missing),
        )
    assert ctx.parts is not None and ctx.episodes is not None  # spans are of them
    if not ctx.episodes["has_control_mode"].any():
        return Section(
            "interventions",
            title,
            intro + " No episode in this build records control mode.",
            tables=tuple(pref_tables),
            summary={"present": True, "interventions": 0, "preferences": pref_summary},
            missing=tuple(missing),
        )
    by_robot = rd.interventions_by_robot(ctx.episodes, spans)
    takeovers = spans.filter(pl.col("kind") == TAKEOVER)
    summary: dict = {
        "present": True,
        "min_takeover_s": min_s,
        "interventions": takeovers.height,
        "manual_s": float(takeovers["duration_s"].sum()),
        "glitches": int((spans["kind"] == GLITCH).sum()),
    }
    days = rpt.days_table(ctx.parts)
    rates = {name: dm.rates(days, ctx.episodes, dm.VIEWS[name]) for name in ("by_robot", "by_day")}
    (overall,) = dm.rates(days, ctx.episodes, ()).to_dicts()
    summary["deployment"] = {"overall": overall, **{name: df.to_dicts() for name, df in rates.items()}}
    if logged is not None:
        by_robot = (
            by_robot.join(rd.logged_by_robot(logged), on=["dataset", "robot_instance"], how="full", coalesce=True)
            .with_columns(
                pl.col("episodes", "interventions", "glitches", "logged", "pairs").fill_null(0),
                pl.col("hours", "manual_s").fill_null(0.0),
            )
            .sort(["dataset", "robot_instance"])
        )
        summary.update(logged=logged.height, logged_manual_s=float(logged["duration_s"].sum()))
    source, column = (
        ("logged interventions", "logged") if logged is not None else ("timeline interventions", "interventions")
    )
    durations = rd.duration_histogram((logged if logged is not None else takeovers)["duration_s"])
    plots: tuple[Plot, ...] = ()
    notes: tuple[str, ...] = ()
    if int(durations["count"].sum()):
        plots = (
            Plot(
                "counts",
                rp.interventions_figure(by_robot, column, source, durations),
                f"{source.capitalize()} per robot instance and their durations (1 s bins; the last bin holds "
                f"longer ones).",
                "bar chart of interventions per robot and duration histogram",
                ("by_robot", "durations"),
            ),
        )
    else:
        notes = (f"No {source} in this build: no counts or durations to draw.",)
    summary.update(by_robot=by_robot.to_dicts(), plotted=source, preferences=pref_summary)
    data = [Data("spans", spans), Data("durations", durations)]
    if logged is not None:
        data.append(Data("logged", logged))
    return Section(
        "interventions",
        title,
        intro,
        plots,
        (
            Table(
                "by_robot",
                "Per robot instance: from the timelines (episodes, hours, interventions, "
                "manual_s, glitches) and, when present, from the preferences stage (logged, pairs).",
                by_robot,
            ),
            Table(
                "ir_by_robot",
                "Deployment metrics per robot instance: IR (fraction of distance under takeover), NIR "
                "(takeovers per km), distance, hours, takeovers and their manual seconds.",
                rates["by_robot"],
            ),
            Table("ir_by_day", "Deployment metrics per UTC day of the tick times.", rates["by_day"]),
            *pref_tables,
        ),
        tuple(data),
        summary,
        tuple(missing),
        notes,
    )


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text)


def _decode_rgb(jpeg: bytes, where: str) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{where}: frame JPEG does not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def frames_section(ctx: Context) -> Section:
    """Frames per dataset and view, and a contact sheet of undistorted frames per dataset."""
    title = "Frames: example undistorted images"
    intro = (
        f"Up to {CONTACT_FRAMES_PER_DATASET} frames per dataset from frames/, the ticks with a frame and a sample "
        f"of smallest seeded hash of (episode, tick); titles give robot, episode and time."
    )
    views = rpt.views_table(ctx.parts, ctx.names) if ctx.parts is not None and ctx.episodes is not None else None
    if views is None:
        return absent("frames", title, intro, [rd.FRAMES])
    assert ctx.parts is not None and ctx.episodes is not None  # views are of them
    coverage_plots, coverage_tables, coverage_notes, coverage = _coverage_parts(ctx, ctx.parts)
    if views.height == 0:
        return Section(
            "frames",
            title,
            intro + " frames/ holds no frames.",
            tuple(coverage_plots),
            tuple(coverage_tables),
            summary={"present": True, "by_view": [], "contact_sheets": {}, "coverage": coverage},
            notes=tuple(coverage_notes),
        )
    plots, data, sheets = list(coverage_plots), [], {}
    robots = dict(ctx.episodes.select("episode_id", "robot_instance").iter_rows())
    chosen = rpt.candidates(ctx.parts, "frame")
    for (dataset_id,), part in chosen.group_by("dataset_id", maintain_order=True):
        dataset = ctx.names.dataset(dataset_id)
        frames = part.select("episode_id", "tick", "width", "height", "jpeg").to_dicts()
        images = [_decode_rgb(f["jpeg"], f"frames/{f['episode_id']}.parquet tick {f['tick']}") for f in frames]
        titles = [f"{robots[f['episode_id']]} · {f['episode_id'][:8]} · {f['tick'] / TICK_HZ:.1f} s" for f in frames]
        name = _slug(dataset)
        listing = pl.DataFrame(
            [
                {
                    "dataset": dataset,
                    "slot": i,
                    "episode_id": f["episode_id"],
                    "robot_instance": robots[f["episode_id"]],
                    "tick": f["tick"],
                    "width": f["width"],
                    "height": f["height"],
                    "jpeg_bytes": len(f["jpeg"]),
                }
                for i, f in enumerate(frames)
            ]
        )
        data.append(Data(f"picks_{name}", listing))
        plots.append(
            Plot(
                f"sheet_{name}",
                rp.contact_sheet_figure(images, titles),
                f"{dataset}: undistorted frames.",
                f"contact sheet of {dataset} frames",
                (f"picks_{name}",),
            )
        )
        sheets[dataset] = len(frames)
    return Section(
        "frames",
        title,
        intro,
        tuple(plots),
        (*coverage_tables, Table("views", "Frames per dataset, target view and size.", views)),
        tuple(data),
        {"present": True, "by_view": views.to_dicts(), "contact_sheets": sheets, "coverage": coverage},
        notes=tuple(coverage_notes),
    )


def min_view_coverage(manifest: dict) -> float:
    """The build's ``params.video.min_view_coverage`` (default: the video stage's)."""
    return float(VideoConfig(**(manifest.get("params", {}).get("video") or {})).min_view_coverage)


def _coverage_parts(ctx: Context, parts: rpt.Partial) -> tuple[list[Plot], list[Table], list[str], list[dict]]:
    """The view-coverage figure and table of the frames section (from the merged partial ``parts``'
    views.json coverages), a note where no episode records one, and the table's rows for the summary."""
    table = rpt.coverage_table(parts, ctx.names)
    if table.height == 0:
        note = "No episode's views.json records a view coverage (a build from before the video stage measured it)."
        return [], [], [note], []
    threshold = min_view_coverage(ctx.manifest)
    caption = (
        f"Per dataset, the mean view coverage of its episodes (share of the 352x128 view's pixels that see the "
        f"source image, from video/<source>/views.json) and the least (dot); episodes below "
        f"min_view_coverage {threshold:g} (dashed) render no frames and are low_view_coverage quarantine rows."
    )
    figure = rp.coverage_figure(table, threshold, ctx.colours)
    plot = Plot("coverage_bars", figure, caption, "view coverage per dataset", ("coverage",))
    tables = [Table("coverage", "View coverage per dataset; partial_view_episodes: below 100 %.", table)]
    notes = [
        f"{r['dataset']}: {r['partial_view_episodes']} of {r['episodes']} episode(s) see the source image with only "
        f"part of the view (least {100 * r['min_coverage']:.1f} %): black borders, or no frames below the threshold."
        for r in table.iter_rows(named=True)
        if r["partial_view_episodes"]
    ]
    return [plot], tables, notes, table.to_dicts()


def gallery_section(ctx: Context) -> Section:
    """Samples with their future trajectory drawn on the frame, the anchors, intervention pairs."""
    return gallery.gallery_section(ctx.root, ctx.names, ctx.colours, ctx.episodes, ctx.parts)


SECTIONS: tuple[Callable[[Context], Section], ...] = (
    volume_section,
    motion_section,
    sync_section,
    fan_section,
    anchors_section,
    normalization_section,
    quarantine_section,
    interventions_section,
    frames_section,
    gallery_section,
)


# --- assembly -----------------------------------------------------------------------------------


# the stage that writes each input, by the first part of its path
STAGE_OF = {
    "episodes.parquet": "episodes",
    "timeline": "ingest",
    "samples": "samples",
    "frames": "video",
    "quarantine.parquet": "quarantine",
    "stats": "normalize",
    "anchors": "anchors",
    "preferences": "preferences",
}


def _stage_of(item: str) -> str | None:
    return STAGE_OF.get(item.split(" ")[0].split("/")[0])


def absence_reason(item: str, manifest: dict, episodes: pl.DataFrame | None) -> str:
    """Why ``item`` (an input path as the page names it) is not in the build: the stage that
    writes it did not run (the product lacks it, or ``--until`` stopped before it), it failed, or
    it ran and wrote none (the anchors: no train samples); from the build's identity (its manifest,
    or what the build DAG passes) and the episodes table. "" when the item is no stage's."""
    stage = _stage_of(item)
    if stage is None:
        return ""
    if not manifest:
        return "no manifest.json (not a finished build), so which stages ran is not known"
    ran = manifest.get("code", {}).get("stages") or {}
    if ran and stage not in ran:
        if manifest.get("until"):
            until = manifest["until"]
            return f"the {stage} stage did not run: the build stopped after {until} (fleetdata build --until {until})"
        return f"the {stage} stage is not in product {manifest.get('product')!r} ({', '.join(sorted(ran))})"
    failed = [f for f in manifest.get("failures", []) if f.get("stage") == stage]
    if failed:
        error = " ".join(str(failed[0].get("error", "")).split())[:200]
        return f"the {stage} stage failed ({len(failed)} task(s); first: {failed[0].get('label')}: {error})"
    if stage == "anchors" and episodes is not None:
        with_samples = episodes.filter(pl.col("samples").fill_null(0) > 0)
        if with_samples.filter(pl.col("split") == "train").height == 0:
            return (
                "the anchors stage fits on train samples only, and no train episode has samples (every episode "
                "with samples fell in val, test or eval)"
            )
    if stage == "preferences":
        return "the preferences stage ran and wrote no table: no fleet log here records control mode and a plan"
    return f"the {stage} stage ran and wrote none (the quarantine section lists what it rejected)"


def build_meta(root: Path, manifest: dict) -> dict:
    """Name, product, schema and code version from the build's manifest (name only without one)."""
    if not manifest:
        return {"name": root.name, "product": None, "schema_version": None, "fleetdata": None}
    return {
        "name": manifest.get("build"),
        "product": manifest.get("product"),
        "schema_version": manifest.get("schema_version"),
        "fleetdata": manifest.get("code", {}).get("fleetdata"),
    }


def jsonable(value):
    """Strict JSON values: non-finite floats (a mean over nothing, say) become None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def previous_files(out: Path) -> set[str]:
    """Files a previous report in ``out`` wrote (from its summary.json), plain names only."""
    try:
        listed = json.loads((out / "summary.json").read_text()).get("files", [])
    except (OSError, ValueError):
        return set()
    return {f for f in listed if isinstance(f, str) and "/" not in f and "\\" not in f and not f.startswith(".")}


def build_report(
    build_dir: Path,
    out_dir: Path | None = None,
    progress: bool = False,
    manifest: dict | None = None,
    registry: Registry | None = None,
    partials: list[str] | None = None,
    merged: rpt.Partial | None = None,
) -> dict:
    """Write the report of ``build_dir`` into ``out_dir`` (default ``build_dir/report``):
    index.html, PNG plots, CSV / JSON data, summary.json. Returns the summary dict.

    ``manifest``: the build's identity (build, product, schema_version, code, params); default:
    its manifest.json. The build DAG passes it, since its manifest is written after the report.
    ``registry``: names datasets and embodiments; default: the one the manifest records, else the
    packaged one. ``partials``: the per-source partials to merge (paths relative to the build, the
    build DAG's report_parts); default: each source's own, where it is still fresh, else computed
    on the fly (:func:`fleetdata.pipeline.report.partials.build_partials`); ``merged``: instead, the
    already merged partial of every source (a benchmark times the merge apart). Cost: reading and
    merging one small partial per source plus drawing: independent of the number of frames.

    Raises FileNotFoundError when ``build_dir`` is not a directory; every other input may be absent.
    """
    root = Path(build_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such build directory")
    out = Path(out_dir) if out_dir is not None else root / "report"
    manifest = manifest if manifest is not None else (rd.read_json(root, "manifest.json") or {})
    names = rd.Names.from_registry(registry if registry is not None else recorded_registry(manifest))
    parts = merged if merged is not None else rpt.build_partials(root, min_takeover_s(manifest), partials)
    behaviour = rpt.behaviour_table(parts, names) if parts is not None else None
    ctx = Context(
        root, names, rp.dataset_colours(names), rpt.episode_table(root, names, parts), behaviour, manifest, parts
    )
    sections = [fn(ctx) for fn in tqdm(SECTIONS, desc="report", unit="section", disable=not progress)]
    files: dict[str, bytes] = {}
    for s in sections:
        files.update(s.files())
    meta = build_meta(root, manifest)
    present = rd.present_inputs(root, parts.stats["inputs"] if parts is not None else {})
    absent_items = [rd.INPUTS[k] for k, v in present.items() if not v] + [m for s in sections for m in s.missing]
    reasons = {m: absence_reason(m, manifest, ctx.episodes) for m in absent_items}
    summary = jsonable(
        {
            "report_version": STAGE_VERSION,
            "build": meta,
            "inputs": present,
            "absent": {rd.INPUTS[k]: reasons[rd.INPUTS[k]] for k, v in present.items() if not v},
            "sections": {
                s.id: {**s.summary, **({"why_missing": {m: reasons[m] for m in s.missing}} if s.missing else {})}
                for s in sections
            },
            "notes": {s.id: list(s.notes) for s in sections if s.notes},
            "files": sorted([*files, "index.html", "summary.json"]),
        }
    )
    title = f"Dataset report: {meta['name']}"
    labels = {"product": "product", "schema_version": "schema", "fleetdata": "fleetdata"}
    line = " · ".join(f"{label} {meta[k]}" for k, label in labels.items() if meta[k] is not None)
    inputs = {rd.INPUTS[k]: v for k, v in present.items()}
    files["index.html"] = render_page(title, line, inputs, sections, reasons).encode()
    stale = previous_files(out) - set(summary["files"])
    for name, content in sorted(files.items()):
        write_bytes_atomic(content, out / name)
    write_json_atomic(summary, out / "summary.json")  # last: a complete summary means a complete report
    for name in sorted(stale):
        (out / name).unlink(missing_ok=True)
    return summary
