"""Deployment metrics from fleet logs: intervention rate (IR) and normalised intervention rate
(NIR) per robot, per segment, per day (UTC) and overall, from a build's 20 Hz timelines.

Inputs: a build folder's ``episodes.parquet`` and ``timeline/*.parquet`` (schemas/tables.py), read
as polars lazy scans with the streaming engine (:mod:`fleetdata.pipeline.report.data`); memory holds
the manual runs and one row per episode and day, not the ticks. Only episodes with
``has_control_mode`` count. Outputs: :func:`deployment_metrics` (a JSON-able dict),
:func:`deployment_table` (the same as plain text). Definitions, exactly (``DEFINITIONS`` repeats
them in the output):

- basis: the ticks of those episodes whose ``control_mode`` is known (0 autonomous, 1 manual);
  ticks of unknown mode (-1: no control message yet) are in no rate, their distance is
  ``unknown_km`` (who drove them is not recorded, so they are neither side of IR).
- a tick's distance (its *cell*): half the odometry step from the previous tick plus half the
  step to the next one, a step being ``hypot(Δx_m, Δy_m)`` between ticks ``k`` and ``k + 1`` of
  the same episode (odom frame, metres). Cells tile the path: an episode's cells sum to its
  odometry path length from its first tick to its last, and a run of ticks [a, b) covers the path
  between the midpoints of its boundary steps (``t_a - 25 ms`` to ``t_b - 25 ms`` at steady
  speed): its n / 20 s centred on its ticks. A mode switch lies somewhere between two ticks, so
  half a step each side is the unbiased attribution; giving a tick the whole step after it would
  put every run half a tick late. Every tick counts, ``valid`` or not: ``valid`` flags a camera
  frame, the pose is odometry interpolated at every tick.
- under takeover: the ticks of the manual runs (:mod:`fleetdata.schemas.interventions`, via
  :func:`~fleetdata.pipeline.report.data.intervention_spans`) of kind ``takeover`` or
  ``manual_at_start``. A ``manual_at_start`` run counts in ``manual_km`` (a human drove those
  metres) but is no event: its takeover began before the episode and is counted where it began
  (the previous segment of the log) or was not recorded; counting it again would double-count
  every takeover a segment cut. A ``glitch`` run (a control-topic blip shorter than
  ``min_takeover_s``) is autonomous distance and no event: the policy kept driving.
- cells are rounded to whole micrometres and every sum is of integers, so the same build gives the
  same numbers however the streaming engine orders its rows.
- ``distance_km``: the basis ticks' cells; ``manual_km``: the cells under takeover;
  ``at_start_km``: those of them in manual_at_start runs.
- ``IR`` = manual_km / distance_km (a fraction, 0..1); null without distance.
- ``interventions``: takeover runs; ``NIR`` = interventions / distance_km, per km; null without
  distance.
- ``manual_s``: the takeover runs' ticks / 20 Hz; ``mean_duration_s`` = manual_s / interventions.
- ``hours``: basis ticks / 20 Hz / 3600.
- day: the UTC date of a tick's ``t_ns``, the source header-stamp clock taken as UTC epoch ns; a
  tick's cell counts on its own day, a takeover (count and seconds) on the day of its first tick.
- segment: one episode (a time-contiguous span of one log), keyed by ``episode_id`` with its
  ``source`` and ``segment_index``.

Limits (what the recorded data can resolve): a takeover's ticks start and end at the first tick
after the control-mode message that reports the switch, so a periodic control topic of period P
places a switch up to P late; and odometry distance inherits the wheel odometry's scale error
(1 : 1 into distance_km and NIR; IR, a ratio of two odometry distances, cancels a uniform scale).
"""

from __future__ import annotations

from pathlib import Path

import polars as pl

from fleetdata.pipeline.report import data as rd
from fleetdata.schemas.interventions import GLITCH, MANUAL_AT_START, MIN_TAKEOVER_S, TAKEOVER
from fleetdata.schemas.registry import recorded_registry
from fleetdata.schemas.tables import CONTROL_AUTONOMOUS, CONTROL_MANUAL, TICK_HZ

DEFINITIONS = {
    "basis": "ticks of episodes with has_control_mode whose control_mode is 0 (autonomous) or 1 (manual); "
    "unknown-mode ticks are in no rate (their distance: unknown_km)",
    "distance_km": "odometry path length: each tick holds half the planar step from the previous tick and half "
    "the step to the next tick of its episode (all ticks, valid or not: valid flags a camera frame)",
    "under_takeover": "ticks of manual runs (schemas/interventions.py) of kind takeover or manual_at_start; "
    "glitch runs (< min_takeover_s) are autonomous distance",
    "manual_km": "distance under takeover; at_start_km: the part in manual_at_start runs (manual distance, no event)",
    "IR": "manual_km / distance_km (fraction); null without distance",
    "interventions": "takeover runs: manual runs of at least min_takeover_s after a non-manual tick",
    "NIR": "interventions / distance_km, interventions per km; null without distance",
    "manual_s": "takeover runs' ticks / 20 Hz (manual_at_start excluded); mean_duration_s = manual_s / interventions",
    "hours": "basis ticks / 20 Hz / 3600",
    "day": "UTC date of the tick time t_ns (source header-stamp clock, taken as UTC epoch ns); a takeover counts "
    "on the day of its first tick",
    "segment": "one episode: a time-contiguous span of one log (episode_id, source, segment_index)",
    "limits": "a periodic control-mode topic of period P records a switch up to P late; distance carries the "
    "wheel odometry's scale error (1:1 into NIR; IR cancels a uniform scale)",
}

# Sums are of integers (micrometres, ticks): a parallel (streaming) sum of floats depends on the
# order rows arrive in, and the report must be the same bytes for the same build.
SUMS = ("distance_um", "manual_um", "at_start_um", "unknown_um", "ticks", "interventions", "manual_ticks", "glitches")
RATE_COLUMNS = (
    "episodes",
    "distance_km",
    "hours",
    "interventions",
    "IR",
    "NIR",
    "manual_s",
    "mean_duration_s",
    "manual_km",
    "at_start_km",
    "glitches",
    "unknown_km",
)
VIEWS = {
    "by_robot": ("dataset", "robot_instance"),
    "by_day": ("day",),
    "by_segment": ("dataset", "robot_instance", "source", "segment_index", "episode_id"),
}


def tick_cells(root: Path, episode_ids: list[str]) -> pl.LazyFrame | None:
    """Per timeline tick of ``episode_ids``: episode_id, tick, t_ns, control_mode and cell_um (the
    tick's distance, module docstring, in whole micrometres). Rows stay in file order (ticks
    ascending within an episode's file, as the ingest writes them); a step joins rows of one
    episode with tick + 1."""
    tl = rd.scan(root, rd.TIMELINE)
    return None if tl is None else cells_of(tl, episode_ids)


def cells_of(timeline: pl.LazyFrame, episode_ids: list[str]) -> pl.LazyFrame:
    """:func:`tick_cells` of the timeline rows ``timeline`` (whole episodes, in file order)."""
    tl = timeline.select("episode_id", "tick", "t_ns", "x_m", "y_m", "control_mode").filter(
        pl.col("episode_id").is_in(episode_ids)
    )
    follows = (pl.col("episode_id") == pl.col("episode_id").shift(1)) & (pl.col("tick") == pl.col("tick").shift(1) + 1)
    step = ((pl.col("x_m") - pl.col("x_m").shift(1)) ** 2 + (pl.col("y_m") - pl.col("y_m").shift(1)) ** 2).sqrt()
    step_in = pl.when(follows).then(step).otherwise(0.0).alias("step_in_m")
    return (
        tl.with_columns(step_in)
        .with_columns(
            (5e5 * (pl.col("step_in_m") + pl.col("step_in_m").shift(-1).fill_null(0.0)))
            .round()
            .cast(pl.Int64)
            .alias("cell_um")
        )
        .select("episode_id", "tick", "t_ns", "control_mode", "cell_um")
    )


def run_ticks(spans: pl.DataFrame) -> pl.DataFrame:
    """Every tick of the manual runs ``spans`` (:func:`~fleetdata.pipeline.report.data.intervention_spans`):
    episode_id, tick, kind, first (the run's first tick) and run_ticks (the run's length)."""
    return (
        spans.select(
            "episode_id",
            pl.int_ranges("start_tick", pl.col("end_tick") + 1, dtype=pl.Int32).alias("tick"),
            "start_tick",
            "kind",
            (pl.col("end_tick") - pl.col("start_tick") + 1).cast(pl.Int64).alias("run_ticks"),
        )
        .explode("tick")
        .with_columns((pl.col("tick") == pl.col("start_tick")).alias("first"))
        .drop("start_tick")
    )


def episode_days(root: Path, episodes: pl.DataFrame, spans: pl.DataFrame) -> pl.DataFrame | None:
    """The sums behind every rate, one row per episode (with has_control_mode) and UTC day:
    episode_id, day ("YYYY-MM-DD"), distance_um, manual_um, at_start_um, unknown_um (micrometres),
    ticks (basis), interventions, manual_ticks (of the takeovers beginning that day), glitches; all
    integers. None without a timeline."""
    tl = rd.scan(root, rd.TIMELINE)
    if tl is None:
        return None
    return days_of(tl, episodes.filter(pl.col("has_control_mode"))["episode_id"].to_list(), spans)


def days_of(timeline: pl.LazyFrame, episode_ids: list[str], spans: pl.DataFrame) -> pl.DataFrame:
    """:func:`episode_days` of the episodes ``episode_ids`` (those with control mode) of the
    timeline rows ``timeline``, given their manual runs ``spans``."""
    cells = cells_of(timeline, episode_ids)
    kind = pl.col("kind")
    known = pl.col("control_mode").is_in([CONTROL_AUTONOMOUS, CONTROL_MANUAL])
    first_of = lambda k: (pl.col("first") & (kind == k)).fill_null(False)  # noqa: E731
    ticks = cells.join(run_ticks(spans).lazy(), on=["episode_id", "tick"], how="left")
    day = pl.col("t_ns").cast(pl.Datetime("ns", "UTC")).dt.date().dt.to_string("%Y-%m-%d").alias("day")
    out = rd.collect(
        ticks.group_by("episode_id", day).agg(
            pl.col("cell_um").filter(known).sum().alias("distance_um"),
            pl.col("cell_um").filter(kind.is_in([TAKEOVER, MANUAL_AT_START])).sum().alias("manual_um"),
            pl.col("cell_um").filter(kind == MANUAL_AT_START).sum().alias("at_start_um"),
            pl.col("cell_um").filter(~known).sum().alias("unknown_um"),
            known.sum().cast(pl.Int64).alias("ticks"),
            first_of(TAKEOVER).sum().cast(pl.Int64).alias("interventions"),
            pl.col("run_ticks").filter(first_of(TAKEOVER)).sum().alias("manual_ticks"),
            first_of(GLITCH).sum().cast(pl.Int64).alias("glitches"),
        )
    )
    return out.sort("episode_id", "day")


def rates(days: pl.DataFrame, episodes: pl.DataFrame, keys: tuple[str, ...]) -> pl.DataFrame:
    """:func:`episode_days` summed over ``keys`` (columns of ``days`` or ``episodes``; none: one
    overall row) with the rates of the module docstring: keys, then ``RATE_COLUMNS``; sorted by keys."""
    meta = [k for k in keys if k not in days.columns]
    df = days.join(episodes.select("episode_id", *meta), on="episode_id", how="left") if meta else days
    aggs = [pl.col("episode_id").n_unique().cast(pl.Int64).alias("episodes"), *(pl.col(c).sum() for c in SUMS)]
    out = df.group_by(keys).agg(aggs).sort(keys) if keys else df.select(aggs)
    per = lambda num, den: pl.when(pl.col(den) > 0).then(pl.col(num) / pl.col(den)).otherwise(None)  # noqa: E731
    out = out.with_columns(
        per("manual_um", "distance_um").alias("IR"),
        *((pl.col(f"{c}_um") / 1e9).alias(f"{c}_km") for c in ("distance", "manual", "at_start", "unknown")),
        (pl.col("ticks") / TICK_HZ / 3600).alias("hours"),
        (pl.col("manual_ticks") / TICK_HZ).alias("manual_s"),
    )
    out = out.with_columns(per("manual_s", "interventions").alias("mean_duration_s"))
    return out.with_columns(per("interventions", "distance_km").alias("NIR")).select(*keys, *RATE_COLUMNS)


def metrics_from(days: pl.DataFrame, episodes: pl.DataFrame, min_takeover_s: float) -> dict:
    """The :func:`deployment_metrics` dict from :func:`episode_days` and the episodes' meta."""
    (overall,) = rates(days, episodes, ()).to_dicts()
    views = {name: rates(days, episodes, keys).to_dicts() for name, keys in VIEWS.items()}
    return {"definitions": DEFINITIONS | {"min_takeover_s": min_takeover_s}, "overall": overall, **views}


def control_episodes(root: Path) -> pl.DataFrame:
    """The build's episodes: episode_id, dataset (registry name: the manifest's registry, else the
    packaged one), robot_instance, source, segment_index, has_control_mode. Raises
    FileNotFoundError without episodes.parquet."""
    eps = rd.scan(root, rd.EPISODES)
    if eps is None:
        raise FileNotFoundError(f"{root / rd.EPISODES}: not in this build")
    names = rd.Names.from_registry(recorded_registry(rd.read_json(root, "manifest.json")))
    return rd.collect(
        eps.select(
            "episode_id",
            rd.name_expr("dataset_id", names.datasets, "dataset"),
            "robot_instance",
            "source",
            "segment_index",
            "has_control_mode",
        )
    ).sort("episode_id")


def deployment_metrics(root: Path, min_takeover_s: float = MIN_TAKEOVER_S) -> dict:
    """IR, NIR, interventions, manual seconds, distance and hours of build ``root`` (module
    docstring): {"definitions", "overall", "by_robot", "by_day", "by_segment"}, JSON-able (rows as
    dicts, sorted by their keys). Raises FileNotFoundError without episodes.parquet; a build
    without timelines or control mode gives zero distance and empty views."""
    root = Path(root)
    episodes = control_episodes(root)
    spans = rd.intervention_spans(root, episodes, min_takeover_s)
    days = episode_days(root, episodes, spans) if spans is not None else None
    if days is None:
        days = pl.DataFrame(schema={"episode_id": pl.String, "day": pl.String} | dict.fromkeys(SUMS, pl.Int64))
    return metrics_from(days, episodes, min_takeover_s)


TABLE_COLUMNS = ("distance_km", "hours", "interventions", "IR", "NIR", "manual_s", "mean_duration_s")


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _block(title: str, rows: list[dict], keys: tuple[str, ...]) -> str:
    columns = (*keys, *TABLE_COLUMNS)
    cells = [list(columns)] + [[_cell(r[c]) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    lines = [
        "  ".join(v.rjust(w) if i >= len(keys) else v.ljust(w) for i, (v, w) in enumerate(zip(row, widths)))
        for row in cells
    ]
    return "\n".join([title, *lines])


def deployment_table(metrics: dict) -> str:
    """:func:`deployment_metrics`'s result as plain-text tables (overall, per robot, per day, per
    segment), for a terminal. IR is a fraction, NIR interventions per km."""
    head = (
        f"IR = manual_km / distance_km; NIR = interventions per km; takeovers: manual runs of at least "
        f"{metrics['definitions']['min_takeover_s']} s"
    )
    blocks = [head, _block("overall", [metrics["overall"]], ())]
    blocks += [_block(name.replace("_", " "), metrics[name], keys) for name, keys in VIEWS.items()]
    return "\n\n".join(blocks) + "\n"
