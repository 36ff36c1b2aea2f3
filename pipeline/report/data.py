"""Report queries: the numbers behind every plot of the dataset report, from a build's tables.

The per-tick and per-sample statistics (motion, sync, behaviour, fan, frames, interventions) come
from the sources' report partials (:mod:`fleetdata.pipeline.report.partials`), which use the
definitions below; what remains here reads the build's small tables. Every query is a polars lazy
plan over the build's files (``pl.scan_parquet`` over the sorted file
list, group_by/agg, collected with the streaming engine), so only the columns a query names are
read and memory holds aggregates, not rows: a build far larger than memory is fine. Functions
return small DataFrames in a fixed order (sorted: deterministic output), or None when their input
is not in the build. Names of datasets and embodiments come from the registry (:class:`Names`),
never from the tables' free-text columns.

Definitions (the report's captions repeat them):

- hours: sum of episode ``duration_s`` / 3600; ticks: sum of ``n_ticks``; frames: rows in
  ``frames/``; samples: rows in ``samples/``.
- speed and yaw rate: ``v_mps`` and ``w_radps`` of valid timeline ticks.
- 4 s path length: polyline length from the origin through the 20 future waypoints of ``traj_m``;
  curvature: heading change over the 4 s (last waypoint's dθ) / path length, for samples moving at
  least ``CURVATURE_MIN_PATH_M``.
- histograms: fixed bins ``[lo + k·w, lo + (k+1)·w)``; values outside the range count in the
  outermost bins.
- interventions from timelines: maximal runs of consecutive ticks with ``control_mode`` = manual,
  at least the labels stage's ``min_intervention_s`` long and after a non-manual tick (shorter runs
  are control-topic glitches); duration = run length / 20 Hz. Logged interventions: the
  preferences stage's ``interventions`` tables (debounced from the control-mode topic itself),
  without those open at the log's start.
- frame offset: |source frame time - tick time| in ms over the timeline ticks that hold a frame.
- GPS-goal share: samples whose ``goal_source`` is "gps" over all samples; goal fit residual:
  ``goal_fit_rms_m`` of the GPS goals.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from fleetdata.schemas import layout
from fleetdata.schemas.interventions import GLITCH, TAKEOVER, run_kinds
from fleetdata.schemas.registry import Registry
from fleetdata.schemas.tables import CONTROL_MANUAL, HORIZON_WAYPOINTS, TICK_HZ

# The report's inputs, as paths or globs of the build layout.
EPISODES = layout.EPISODES
TIMELINE = layout.pattern(layout.TIMELINE)
SAMPLES = layout.pattern(layout.SAMPLES)
FRAMES = layout.pattern(layout.FRAMES)
QUARANTINE = layout.QUARANTINE
NORMALIZATION = layout.NORMALIZATION
ANCHORS = layout.ANCHORS
ANCHORS_META = layout.ANCHORS_META
ASSIGNMENT = layout.ANCHOR_ASSIGNMENT
USAGE = layout.ANCHOR_USAGE
PREFERENCES = f"{layout.PREFERENCES_DIR}/**/*.parquet"

#: every input the report reads, by the name the page and summary use
INPUTS = {
    "episodes": EPISODES,
    "timeline": TIMELINE,
    "samples": SAMPLES,
    "frames": FRAMES,
    "quarantine": QUARANTINE,
    "normalization": NORMALIZATION,
    "anchors": ANCHORS,
    "anchors_meta": ANCHORS_META,
    "anchor_usage": USAGE,  # not assignment.parquet: a build on an object store does not fetch it for the report
    "preferences": PREFERENCES,
}

STOP_SPEED_MPS = 0.05  # below this a tick counts as stopped
CURVATURE_MIN_PATH_M = 0.5  # shorter paths make heading / length meaningless
GROUP_KEYS = ("dataset", "embodiment", "robot_instance", "split")


@dataclass(frozen=True)
class Names:
    """Registry names by stable id; unknown ids get an explicit 'unregistered id N'."""

    datasets: dict[int, str]
    embodiments: dict[int, str]

    @staticmethod
    def from_registry(registry: Registry) -> Names:
        return Names(
            {d.id: d.name for d in registry.datasets.values()}, {e.id: e.name for e in registry.embodiments.values()}
        )

    def dataset(self, dataset_id: int | None) -> str:
        if dataset_id is None:
            return "unknown"
        return self.datasets.get(int(dataset_id), f"unregistered id {int(dataset_id)}")


def name_expr(column: str, names: dict[int, str], alias: str) -> pl.Expr:
    """``column`` (an id) mapped to its registry name, as column ``alias``."""
    return (
        pl.col(column)
        .replace_strict(names, default=pl.format("unregistered id {}", pl.col(column)), return_dtype=pl.String)
        .fill_null("unknown")
        .alias(alias)
    )


@dataclass(frozen=True)
class BinSpec:
    """``n`` fixed bins of width ``width`` from ``lo``; out-of-range values go to the end bins."""

    lo: float
    width: float
    n: int

    def edges(self) -> np.ndarray:
        return self.lo + self.width * np.arange(self.n + 1)

    def grid(self) -> pl.DataFrame:
        """Every bin: bin, lo, hi."""
        edges = self.edges()
        return pl.DataFrame({"bin": np.arange(self.n, dtype=np.int32), "lo": edges[:-1], "hi": edges[1:]})

    def index(self, value: pl.Expr) -> pl.Expr:
        # float64 on purpose: the same IEEE operations as a numpy recomputation, bin for bin
        return ((value.cast(pl.Float64) - self.lo) / self.width).floor().clip(0, self.n - 1).cast(pl.Int32)


HISTOGRAMS = {
    "speed_mps": BinSpec(-1.0, 0.05, 80),
    "yaw_rate_radps": BinSpec(-2.0, 0.05, 80),
    "path_length_4s_m": BinSpec(0.0, 0.1, 120),
    "curvature_radpm": BinSpec(-2.0, 0.05, 80),
}
INTERVENTION_BINS = BinSpec(0.0, 1.0, 60)
SYNC_HISTOGRAMS = {"frame_offset_ms": BinSpec(0.0, 1.0, 60), "goal_fit_rms_m": BinSpec(0.0, 0.1, 30)}
# episodes' view coverage (share of the view's pixels that see the source image): 1 % bins, the
# last one [1.00, 1.01) holding exactly full views
COVERAGE_BINS = BinSpec(0.0, 0.01, 101)


def collect(lf: pl.LazyFrame) -> pl.DataFrame:
    return lf.collect(engine="streaming")


def input_files(root: Path, pattern: str) -> list[Path]:
    """The build's files matching ``pattern``, sorted, without hidden (temporary) files."""
    return sorted(p for p in root.glob(pattern) if p.is_file() and not p.name.startswith("."))


def scan(root: Path, pattern: str) -> pl.LazyFrame | None:
    """A lazy scan over the sorted files of ``pattern``; None when there are none."""
    files = input_files(root, pattern)
    return pl.scan_parquet(files) if files else None


#: the inputs the report learns about from the per-source partials, not from the files
FROM_PARTIALS = ("timeline", "samples", "frames")


def present_inputs(root: Path, from_partials: dict[str, bool]) -> dict[str, bool]:
    """Which inputs the build holds: those of :data:`FROM_PARTIALS` as the partials say (the report
    task's workspace holds no timeline, sample or frame file), the others from the files."""
    return {
        name: bool(from_partials.get(name)) if name in FROM_PARTIALS else bool(input_files(root, pattern))
        for name, pattern in INPUTS.items()
    }


def read_parquet_rows(root: Path, rel: str, columns: list[str]) -> list[dict] | None:
    """The rows of the table ``rel`` (those columns), None when it is not in the build."""
    path = root / rel
    return pq.read_table(path, columns=columns).to_pylist() if path.is_file() else None


def read_json(root: Path, rel: str) -> dict | None:
    path = root / rel
    return json.loads(path.read_text()) if path.is_file() else None


# --- volume -------------------------------------------------------------------------------------


def per_episode(root: Path, names: Names) -> pl.DataFrame | None:
    """One row per episode, sorted by id: episode_id, dataset_id, embodiment_id, robot_instance,
    split, duration_s, n_ticks, has_control_mode, its rows in frames/ and samples/ (null when that
    folder is not in the build, 0 for an episode without rows), and the registry names dataset and
    embodiment."""
    eps = scan(root, EPISODES)
    if eps is None:
        return None
    eps = eps.select(
        "episode_id",
        "dataset_id",
        "embodiment_id",
        "robot_instance",
        "split",
        "duration_s",
        "n_ticks",
        "has_control_mode",
    )
    for column, pattern in (("frames", FRAMES), ("samples", SAMPLES)):
        rows = scan(root, pattern)
        if rows is None:
            eps = eps.with_columns(pl.lit(None, pl.Int64).alias(column))
        else:
            counts = rows.group_by("episode_id").agg(pl.len().cast(pl.Int64).alias(column))
            eps = eps.join(counts, on="episode_id", how="left").with_columns(pl.col(column).fill_null(0))
    eps = eps.with_columns(
        name_expr("dataset_id", names.datasets, "dataset"), name_expr("embodiment_id", names.embodiments, "embodiment")
    )
    return collect(eps).sort("episode_id")


def _sum_or_null(column: str) -> pl.Expr:
    """Sum, but null when the column is all null (its input is not in the build)."""
    return pl.when(pl.col(column).is_not_null().any()).then(pl.col(column).sum()).otherwise(None).alias(column)


def volume_by(episodes: pl.DataFrame, key: str) -> pl.DataFrame:
    """Episodes, hours, ticks, frames and samples per value of ``key`` (a column of
    :func:`per_episode`), sorted by hours descending, then key."""
    return (
        episodes.group_by(key)
        .agg(
            pl.len().cast(pl.Int64).alias("episodes"),
            (pl.col("duration_s").sum() / 3600).alias("hours"),
            pl.col("n_ticks").cast(pl.Int64).sum().alias("ticks"),
            _sum_or_null("frames"),
            _sum_or_null("samples"),
        )
        .sort(["hours", key], descending=[True, False])
    )


def volume_total(episodes: pl.DataFrame) -> dict:
    """The whole build's episodes, hours, ticks, frames and samples (frames / samples None when absent)."""
    return volume_by(episodes.with_columns(pl.lit("all").alias("scope")), "scope").drop("scope").row(0, named=True)


# --- motion -------------------------------------------------------------------------------------


def dataset_of_episodes(root: Path) -> pl.LazyFrame | None:
    eps = scan(root, EPISODES)
    return None if eps is None else eps.select("episode_id", "dataset_id")


def path_length_expr(column: str = "traj_m") -> pl.Expr:
    """Polyline length of the 20 waypoints from the origin, summed waypoint by waypoint."""
    total, px, py = None, pl.lit(0.0), pl.lit(0.0)
    for i in range(HORIZON_WAYPOINTS):
        x = pl.col(column).arr.get(3 * i).cast(pl.Float64)
        y = pl.col(column).arr.get(3 * i + 1).cast(pl.Float64)
        seg = ((x - px) * (x - px) + (y - py) * (y - py)).sqrt()
        total = seg if total is None else total + seg
        px, py = x, y
    assert total is not None  # HORIZON_WAYPOINTS > 0
    return total


# --- anchors ------------------------------------------------------------------------------------


def load_anchors(root: Path) -> np.ndarray | None:
    """``anchors/anchors.npy`` as float64 (K, 20, 3) normalised (dx/s, dy/s, dθ/π); None if absent."""
    path = root / ANCHORS
    if not path.is_file():
        return None
    anchors = np.load(path, allow_pickle=False).astype(np.float64)
    if anchors.ndim != 3 or anchors.shape[1:] != (HORIZON_WAYPOINTS, 3):
        raise ValueError(f"{path}: shape {anchors.shape}, expected (K, {HORIZON_WAYPOINTS}, 3)")
    return anchors


def anchor_usage(root: Path, names: Names) -> tuple[pl.DataFrame, str] | None:
    """Samples per (dataset, anchor_id), from anchors/usage.parquet (the anchors stage's counts),
    else anchors/assignment.parquet; with the name of the file used. None when neither has any."""
    assignment, eps, usage_file = scan(root, ASSIGNMENT), dataset_of_episodes(root), scan(root, USAGE)
    if usage_file is not None:
        rows, source = usage_file.select("dataset_id", "anchor_id", "count"), USAGE
        usage = collect(rows.group_by("dataset_id", "anchor_id").agg(pl.col("count").sum().cast(pl.Int64)))
        usage = usage.with_columns(
            name_expr("dataset_id", names.datasets, "dataset"), pl.col("anchor_id").cast(pl.Int64)
        ).filter(pl.col("count") > 0)
        if usage.height:
            return usage.sort(["anchor_id", "dataset_id"]).select("dataset", "anchor_id", "count"), source
    if assignment is None or eps is None:
        return None  # the samples' anchor_id: the report's partials count those
    rows, source = assignment.select("episode_id", "anchor_id").join(eps, on="episode_id", how="left"), ASSIGNMENT
    usage = collect(rows.group_by("dataset_id", "anchor_id").agg(pl.len().cast(pl.Int64).alias("count")))
    if usage.height == 0:
        return None
    usage = usage.with_columns(name_expr("dataset_id", names.datasets, "dataset"), pl.col("anchor_id").cast(pl.Int64))
    return usage.sort(["anchor_id", "dataset_id"]).select("dataset", "anchor_id", "count"), source


def dataset_scales(root: Path) -> dict[str, float]:
    """Each dataset's scale s_d (metres per normalised unit) from stats/normalization.json."""
    norm = read_json(root, NORMALIZATION) or {}
    return {
        name: float(d["scale"]["scale_m"]) for name, d in sorted(norm.get("datasets", {}).items()) if d.get("scale")
    }


def usage_evenness(counts: np.ndarray) -> dict:
    """How evenly K anchors are used: unused anchors, min / max count, max/mean ratio, coefficient
    of variation and normalised entropy (1 = perfectly even)."""
    total = int(counts.sum())
    k = len(counts)
    p = counts[counts > 0] / total
    entropy = float(-(p * np.log(p)).sum() / np.log(k)) if k > 1 else 1.0
    return {
        "anchors": k,
        "assigned": total,
        "unused": int((counts == 0).sum()),
        "min_count": int(counts.min()),
        "max_count": int(counts.max()),
        "max_over_mean": float(counts.max() / (total / k)),
        "cv": float(counts.std() / counts.mean()),
        "normalised_entropy": entropy,
    }


# --- normalisation ------------------------------------------------------------------------------


def normalization_table(root: Path, clipped_share: dict[str, float]) -> pl.DataFrame | None:
    """Per dataset from stats/normalization.json: scale and where it came from, targets, extent
    quantiles, the clip rate the stats report, and the share of samples flagged clipped."""
    norm = read_json(root, NORMALIZATION)
    if norm is None:
        return None
    rows = []
    for name, d in sorted(norm.get("datasets", {}).items(), key=lambda kv: kv[1]["dataset_id"]):
        scale = d.get("scale") or {}
        stats = d.get("stats") or {}  # null: no train targets (embodiment_reach or config scale)
        extent = stats.get("extent_m", {})
        rows.append(
            {
                "dataset": name,
                "scale_m": scale.get("scale_m"),
                "scale_source": scale.get("scale_source"),
                "frozen": scale.get("frozen"),
                "data_scale_m": scale.get("data_scale_m"),
                "episodes": d.get("n_episodes"),
                "targets": stats.get("count"),
                "extent_q50_m": extent.get("q50"),
                "extent_q95_m": extent.get("q95"),
                "extent_q99_m": extent.get("q99"),
                "clip_rate": scale.get("clip_rate"),
                "clipped_sample_share": clipped_share.get(name),
            }
        )
    schema = {
        "dataset": pl.String,
        "scale_m": pl.Float64,
        "scale_source": pl.String,
        "frozen": pl.Boolean,
        "data_scale_m": pl.Float64,
        "episodes": pl.Int64,
        "targets": pl.Int64,
        "extent_q50_m": pl.Float64,
        "extent_q95_m": pl.Float64,
        "extent_q99_m": pl.Float64,
        "clip_rate": pl.Float64,
        "clipped_sample_share": pl.Float64,
    }
    return pl.DataFrame(rows, schema=schema)


# --- quarantine ---------------------------------------------------------------------------------


def quarantine_tables(root: Path) -> tuple[pl.DataFrame, pl.DataFrame] | None:
    """(by reason: stage, reason, rows, sources, lost_s; by source: source, stage, reason, rows),
    most rows first. lost_s sums the rejected spans that have a time range."""
    q = scan(root, QUARANTINE)
    if q is None:
        return None
    span_s = (pl.col("t_end_ns") - pl.col("t_start_ns")).cast(pl.Float64) / 1e9
    by_reason = collect(
        q.group_by("stage", "reason").agg(
            pl.len().cast(pl.Int64).alias("rows"),
            pl.col("source").n_unique().cast(pl.Int64).alias("sources"),
            span_s.sum().alias("lost_s"),
        )
    )
    by_source = collect(q.group_by("source", "stage", "reason").agg(pl.len().cast(pl.Int64).alias("rows")))
    return (
        by_reason.sort(["rows", "stage", "reason"], descending=[True, False, False]),
        by_source.sort(["rows", "source", "stage", "reason"], descending=[True, False, False, False]),
    )


# --- interventions ------------------------------------------------------------------------------


def intervention_spans(root: Path, episodes: pl.DataFrame, min_takeover_s: float) -> pl.DataFrame | None:
    """Every manual run: episode_id, dataset, robot_instance, start_tick, end_tick (inclusive),
    duration_s and kind; sorted by episode and start. kind (:func:`fleetdata.schemas.interventions.run_kinds`,
    the labels stage's definition): "takeover" (at least ``min_takeover_s`` and after a non-manual
    tick: a human intervention), "glitch" (shorter: a control-topic blip) or "manual_at_start" (the
    episode begins in manual mode).

    A run's first tick is a manual tick whose previous tick is not manual, its last one a manual
    tick whose next tick is not (anti-joins, so the scan streams); the k-th start and the k-th end
    of an episode belong to the same run."""
    tl = scan(root, TIMELINE)
    if tl is None:
        return None
    spans = manual_spans(tl, min_takeover_s)
    meta = episodes.select("episode_id", "dataset", "robot_instance")
    return (
        spans.join(meta, on="episode_id", how="left")
        .select("episode_id", "dataset", "robot_instance", "start_tick", "end_tick", "duration_s", "kind")
        .sort(["episode_id", "start_tick"])
    )


def manual_spans(timeline: pl.LazyFrame, min_takeover_s: float) -> pl.DataFrame:
    """The manual runs of ``timeline`` (timeline rows: episode_id, tick, control_mode), as
    :func:`intervention_spans` without the episode columns: episode_id, start_tick, end_tick,
    duration_s, kind; sorted by episode and start."""
    manual = timeline.filter(pl.col("control_mode") == CONTROL_MANUAL).select("episode_id", "tick")
    keys = ["episode_id", "tick"]
    first = manual.join(manual.with_columns(pl.col("tick") + 1), on=keys, how="anti")  # a run's first tick
    last = manual.join(manual.with_columns(pl.col("tick") - 1), on=keys, how="anti")
    starts, ends = (df.sort(keys) for df in pl.collect_all([first, last], engine="streaming"))
    spans = pl.DataFrame(
        {"episode_id": starts["episode_id"], "start_tick": starts["tick"], "end_tick": ends["tick"]},
        schema={"episode_id": pl.String, "start_tick": pl.Int32, "end_tick": pl.Int32},
    )
    n_ticks = spans["end_tick"] - spans["start_tick"] + 1
    return spans.with_columns(
        (n_ticks / TICK_HZ).alias("duration_s"),
        pl.Series("kind", run_kinds(spans["start_tick"].to_numpy(), n_ticks.to_numpy(), min_takeover_s), pl.String),
    ).sort(["episode_id", "start_tick"])


def interventions_by_robot(episodes: pl.DataFrame, spans: pl.DataFrame) -> pl.DataFrame:
    """Per robot instance of the episodes that record control mode: dataset, episodes, hours,
    interventions (takeovers), manual_s and mean_duration_s (of takeovers), interventions_per_hour,
    glitches."""
    logged = episodes.filter(pl.col("has_control_mode"))
    hours = logged.group_by("dataset", "robot_instance").agg(
        pl.len().cast(pl.Int64).alias("episodes"), (pl.col("duration_s").sum() / 3600).alias("hours")
    )
    takeover = pl.col("kind") == TAKEOVER
    per = spans.group_by("dataset", "robot_instance").agg(
        takeover.sum().cast(pl.Int64).alias("interventions"),
        pl.col("duration_s").filter(takeover).sum().alias("manual_s"),
        pl.col("duration_s").filter(takeover).mean().alias("mean_duration_s"),
        (pl.col("kind") == GLITCH).sum().cast(pl.Int64).alias("glitches"),
    )
    out = hours.join(per, on=["dataset", "robot_instance"], how="full", coalesce=True).with_columns(
        pl.col("episodes").fill_null(0),
        pl.col("hours").fill_null(0.0),
        pl.col("interventions").fill_null(0),
        pl.col("manual_s").fill_null(0.0),
        pl.col("glitches").fill_null(0),
    )
    out = out.with_columns(
        pl.when(pl.col("hours") > 0)
        .then(pl.col("interventions") / pl.col("hours"))
        .otherwise(None)
        .alias("interventions_per_hour")
    )
    return out.sort(["dataset", "robot_instance"]).select(
        "dataset",
        "robot_instance",
        "episodes",
        "hours",
        "interventions",
        "manual_s",
        "mean_duration_s",
        "interventions_per_hour",
        "glitches",
    )


def duration_histogram(durations_s: pl.Series, spec: BinSpec = INTERVENTION_BINS) -> pl.DataFrame:
    """Interventions per duration bin: bin, lo_s, hi_s, count (every bin listed)."""
    counts = (
        pl.DataFrame({"duration_s": durations_s})
        .group_by(spec.index(pl.col("duration_s")).alias("bin"))
        .agg(pl.len().cast(pl.Int64).alias("count"))
    )
    grid = spec.grid().rename({"lo": "lo_s", "hi": "hi_s"})
    return grid.join(counts, on="bin", how="left").with_columns(pl.col("count").fill_null(0)).sort("bin")


def logged_interventions(root: Path, names: Names) -> pl.DataFrame | None:
    """The preferences stage's interventions tables (debounced from the control-mode topic), those
    whose takeover lies in the log (not ``open_start``): dataset, robot_instance, source,
    duration_s, n_pairs; sorted by source and start. None when preferences/ has none."""
    files = preference_files(root, "interventions")
    if not files:
        return None
    rows = collect(
        pl.scan_parquet(files)
        .filter(~pl.col("open_start"))
        .select("dataset_id", "robot_instance", "source", "start_ns", "duration_s", "n_pairs")
    )
    return (
        rows.with_columns(name_expr("dataset_id", names.datasets, "dataset"))
        .sort(["source", "start_ns"])
        .select("dataset", "robot_instance", "source", "duration_s", "n_pairs")
    )


def logged_by_robot(logged: pl.DataFrame) -> pl.DataFrame:
    """Per dataset and robot: logged interventions, their manual seconds and mean duration, pairs."""
    return (
        logged.group_by("dataset", "robot_instance")
        .agg(
            pl.len().cast(pl.Int64).alias("logged"),
            pl.col("duration_s").sum().alias("logged_manual_s"),
            pl.col("duration_s").mean().alias("logged_mean_duration_s"),
            pl.col("n_pairs").cast(pl.Int64).sum().alias("pairs"),
        )
        .sort(["dataset", "robot_instance"])
    )


def pair_skips(root: Path) -> pl.DataFrame | None:
    """Pair candidates the preferences stage skipped, by reason, summed over preferences/summary/*.json."""
    files = input_files(root, f"{layout.PREFERENCES_DIR}/summary/*.json")
    if not files:
        return None
    skipped: Counter = Counter()
    for f in files:
        skipped.update(json.loads(f.read_text()).get("skipped", {}))
    rows = sorted(skipped.items(), key=lambda kv: (-kv[1], kv[0]))
    return pl.DataFrame(rows, schema={"reason": pl.String, "skipped": pl.Int64}, orient="row")


def preference_tables(root: Path) -> pl.DataFrame | None:
    """What preferences/ holds: table (the file's ``fleetdata.table`` schema metadata, else its
    folder or file name under preferences/), files, rows (from Parquet footers, no data read)."""
    files = input_files(root, PREFERENCES)
    if not files:
        return None
    rows = [{"table": preference_table_name(root, f), "rows": pq.ParquetFile(f).metadata.num_rows} for f in files]
    return (
        pl.DataFrame(rows, schema={"table": pl.String, "rows": pl.Int64})
        .group_by("table")
        .agg(pl.len().cast(pl.Int64).alias("files"), pl.col("rows").sum())
        .sort("table")
    )


def preference_table_name(root: Path, path: Path) -> str:
    meta = pq.read_schema(path).metadata or {}
    if b"fleetdata.table" in meta:
        return meta[b"fleetdata.table"].decode()
    rel = path.relative_to(root / "preferences")
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def preference_files(root: Path, table: str) -> list[Path]:
    """The Parquet files under preferences/ that hold ``table`` (see :func:`preference_table_name`)."""
    return [f for f in input_files(root, PREFERENCES) if preference_table_name(root, f) == table]


def preference_pairs(root: Path, names: Names) -> pl.DataFrame | None:
    """Per dataset and robot, over preferences/ files of table preference_pairs: pairs, the share
    whose x+ and x- fall on different anchors, and the mean plan age in seconds."""
    files = preference_files(root, "preference_pairs")
    if not files:
        return None
    pairs = (
        pl.scan_parquet(files)
        .group_by("dataset_id", "robot_instance")
        .agg(
            pl.len().cast(pl.Int64).alias("pairs"),
            (pl.col("h_plus") != pl.col("h_minus")).cast(pl.Float64).mean().alias("distinct_anchor_share"),
            (pl.col("plan_age_ns").cast(pl.Float64).mean() / 1e9).alias("mean_plan_age_s"),
        )
    )
    out = collect(pairs).with_columns(name_expr("dataset_id", names.datasets, "dataset"))
    return out.sort(["dataset_id", "robot_instance"]).select(
        "dataset", "robot_instance", "pairs", "distinct_anchor_share", "mean_plan_age_s"
    )
