"""Report figures: one function per plot, from the report's tables to PNG bytes.

Figures are :class:`matplotlib.figure.Figure` objects rendered by the Agg canvas (no pyplot, no
rcParams changes: nothing global), saved without the "Software" metadata so the same numbers give
the same PNG bytes. Trajectory plots use the robot frame drawn from above: forward (x) up, left
(y) to the left. Each dataset keeps one colour across the page (tab10 by registry id).
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Literal

import numpy as np
import polars as pl
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator

from fleetdata.pipeline.report.data import Names

DPI = 100
FONT_PT = 8
GREY = "#888888"
TOP_BARS = 30  # bar charts over robots or sources show the largest this many


def dataset_colours(names: Names) -> dict[str, tuple]:
    """A stable colour per registered dataset name (tab10 by registry id)."""
    tab = colormaps["tab10"]
    return {name: tab(i % 10) for i, name in sorted(names.datasets.items())}


def png_bytes(fig: Figure) -> bytes:
    """Render with Agg; no timestamps or software tags, so the bytes depend only on the figure."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _figure(
    width_in: float, height_in: float, layout: Literal["constrained", "compressed", "tight"] | None = "constrained"
) -> Figure:
    """A figure, laid out by matplotlib unless ``layout`` is None (the figure places its axes itself)."""
    return Figure(figsize=(width_in, height_in), dpi=DPI, layout=layout)


def _style(ax, title: str = "", xlabel: str = "", ylabel: str = "") -> None:
    ax.set_title(title, fontsize=FONT_PT + 1)
    ax.set_xlabel(xlabel, fontsize=FONT_PT)
    ax.set_ylabel(ylabel, fontsize=FONT_PT)
    ax.tick_params(labelsize=FONT_PT)
    ax.grid(True, color="#e4e4e4", linewidth=0.6)
    ax.set_axisbelow(True)


def _share_axis(ax) -> None:
    """A y axis of shares from 0 (all-zero bars would otherwise get matplotlib's symmetric -0.05..0.05)."""
    ax.set_ylim(0, max(ax.get_ylim()[1], 0.05))


def _colour(colours: Mapping[str, tuple], dataset: str):
    return colours.get(dataset, GREY)


def _robot_axes(ax, title: str) -> None:
    """Top view of the robot frame: forward up, left to the left, metres, equal scale."""
    _style(ax, title, "y, left (m)", "x, forward (m)")
    ax.set_aspect("equal", adjustable="datalim")
    if not ax.xaxis_inverted():
        ax.invert_xaxis()


def volume_figure(tables: Mapping[str, pl.DataFrame]) -> bytes:
    """Hours per value of each grouping (dataset, embodiment, robot, split), labelled with
    episode counts; at most TOP_BARS bars per panel."""
    n_max = max(min(t.height, TOP_BARS) for t in tables.values())
    fig = _figure(11, max(4.0, 1.2 + 0.22 * n_max * 2))
    axes = fig.subplots(2, 2).ravel()
    for ax, (key, table) in zip(axes, tables.items()):
        top = table.head(TOP_BARS)
        labels = [str(v) for v in top[key]][::-1]
        hours = top["hours"].to_numpy()[::-1]
        bars = ax.barh(labels, hours, color="#4c72b0")
        ax.bar_label(bars, [f"{e} ep" for e in top["episodes"].to_list()[::-1]], fontsize=FONT_PT - 1, padding=2)
        more = f" (top {TOP_BARS} of {table.height})" if table.height > TOP_BARS else ""
        _style(ax, f"hours per {key.replace('_', ' ')}{more}", "hours")
        ax.margins(x=0.2)
    return png_bytes(fig)


def _zoom_to_counts(ax, table: pl.DataFrame, lo: str, hi: str) -> None:
    """x limits around the occupied bins (one bin of margin): the fixed ranges are wide enough
    for any fleet, so most bins are empty in any one build."""
    used = table.filter(pl.col("count") > 0)
    if used.height:
        pad = float(used[hi][0] - used[lo][0])
        first, last = used.select(pl.col(lo).min(), pl.col(hi).max()).row(0)
        ax.set_xlim(float(first) - pad, float(last) + pad)


AXIS_LABELS = {
    "speed_mps": "speed (m/s)",
    "yaw_rate_radps": "yaw rate (rad/s)",
    "path_length_4s_m": "4 s path length (m)",
    "curvature_radpm": "curvature over 4 s (rad/m)",
}


def histograms_figure(hists: Mapping[str, pl.DataFrame], colours: Mapping[str, tuple]) -> bytes:
    """One panel per quantity, two per row; per dataset, the share of its values in each bin (step lines)."""
    rows = max(1, math.ceil(len(hists) / 2))
    fig = _figure(11, 3.25 * rows)
    axes = np.atleast_1d(fig.subplots(rows, 2)).ravel()
    for ax in axes[len(hists) :]:
        ax.set_visible(False)
    for ax, (quantity, table) in zip(axes, hists.items()):
        for (dataset,), part in table.group_by("dataset", maintain_order=True):
            edges = np.append(part["lo"].to_numpy(), part["hi"][-1])
            ax.stairs(part["share"].to_numpy(), edges, label=dataset, color=_colour(colours, dataset), linewidth=1.4)
        _zoom_to_counts(ax, table, "lo", "hi")
        _style(ax, AXIS_LABELS.get(quantity, quantity), AXIS_LABELS.get(quantity, quantity), "share per bin")
        ax.legend(fontsize=FONT_PT - 1, frameon=False)
    return png_bytes(fig)


BEHAVIOURS = ("stationary_share", "reversing_share", "near_intervention_share", "clipped_share", "stopped_tick_share")


def behaviour_figure(table: pl.DataFrame, colours: Mapping[str, tuple]) -> bytes:
    """Grouped bars: per behaviour flag, the share of each dataset's samples (or ticks) with it."""
    fig = _figure(11, 3.4)
    ax = fig.subplots()
    flags = [f for f in BEHAVIOURS if table[f].null_count() < table.height]
    width = 0.8 / max(1, table.height)
    x = np.arange(len(flags))
    for i, row in enumerate(table.iter_rows(named=True)):
        values = [row[f] if row[f] is not None else 0.0 for f in flags]
        ax.bar(
            x + (i - (table.height - 1) / 2) * width,
            values,
            width,
            label=row["dataset"],
            color=_colour(colours, row["dataset"]),
        )
    ax.set_xticks(x, [f.removesuffix("_share").replace("_", " ") for f in flags])
    _style(ax, "stops, reversals, interventions and clipping", "", "share")
    _share_axis(ax)
    ax.legend(fontsize=FONT_PT - 1, frameon=False)
    return png_bytes(fig)


def _panel_grid(fig: Figure, n: int, cols: int):
    """``n`` axes in rows of ``cols``; the grid's spare cells are hidden."""
    rows = max(1, math.ceil(n / cols))
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    return axes[:n]


def _top_view_panels(
    trajs: Mapping[str, np.ndarray],
    colours: Mapping[str, tuple],
    panel_in: tuple[float, float],
    alpha: float,
    title: Callable[[str, int], str],
) -> bytes:
    """One top-view panel per dataset of its trajectories (N, 20, 3) in metres from the robot at t,
    each drawn from the origin; ``panel_in`` (w, h) inches per panel, ``title(dataset, N)``."""
    cols = min(4, len(trajs))
    fig = _figure(panel_in[0] * cols, panel_in[1] * math.ceil(len(trajs) / cols))
    axes = _panel_grid(fig, len(trajs), cols)
    for ax, (dataset, traj) in zip(axes, trajs.items()):
        xy = np.concatenate([np.zeros((len(traj), 1, 2)), traj[:, :, :2]], axis=1)
        for path in xy:
            ax.plot(path[:, 1], path[:, 0], color=_colour(colours, dataset), alpha=alpha, linewidth=0.8)
        ax.plot([0], [0], marker="^", color="black", markersize=5)
        _robot_axes(ax, title(dataset, len(traj)))
    return png_bytes(fig)


def fan_figure(fans: Mapping[str, np.ndarray], colours: Mapping[str, tuple]) -> bytes:
    """Per dataset, its sampled 4 s trajectories (N, 20, 3) in metres from the robot at t."""
    return _top_view_panels(fans, colours, (3.0, 3.4), 0.25, lambda dataset, n: f"{dataset} ({n} samples)")


def anchors_grid_figure(
    anchors_m: Mapping[str, np.ndarray], counts: np.ndarray | None, colours: Mapping[str, tuple]
) -> bytes:
    """Every anchor in its own cell of one metric grid: its path in metres at each dataset's scale
    (a colour each), labelled with its id and usage count; one scale bar for all cells.

    One axes with translated paths rather than K subplots: the same picture, in a fraction of the
    time (each matplotlib axes costs tens of milliseconds)."""
    k = next(iter(anchors_m.values())).shape[0]
    cols = math.ceil(math.sqrt(k))
    rows = math.ceil(k / cols)
    every = np.concatenate([a[:, :, :2] for a in anchors_m.values()])
    lateral_m = max(float(np.abs(every[:, :, 1]).max()), 0.1)
    back_m, ahead_m = min(float(every[:, :, 0].min()), 0.0), max(float(every[:, :, 0].max()), 0.1)
    cell_w, cell_h = 2.3 * lateral_m, 1.35 * (ahead_m - back_m)
    fig = _figure(11, 11 * rows * cell_h / (cols * cell_w) + 0.6)
    ax = fig.subplots()
    for a in range(k):
        # the robot sits mid-cell, ahead_m below the cell top less a margin for the label
        cx, cy = (a % cols + 0.5) * cell_w, -(a // cols) * cell_h - 0.15 * cell_h - ahead_m
        ax.add_patch(
            Rectangle(
                (cx - cell_w / 2, -(a // cols + 1) * cell_h),
                cell_w,
                cell_h,
                fill=False,
                edgecolor="#e0e0e0",
                linewidth=0.6,
            )
        )
        for dataset, anchors in anchors_m.items():
            x = np.concatenate([[0.0], anchors[a, :, 0]])
            y = np.concatenate([[0.0], anchors[a, :, 1]])
            ax.plot(cx - y, cy + x, color=_colour(colours, dataset), linewidth=1.0, label=dataset if a == 0 else None)
        label = f"#{a}" + (f" n={int(counts[a])}" if counts is not None else "")
        ax.text(
            cx - cell_w / 2 + 0.03 * cell_w,
            -(a // cols) * cell_h - 0.03 * cell_h,
            label,
            fontsize=FONT_PT - 1,
            va="top",
            ha="left",
        )
    bar_m = _nice_length(cell_w / 2)
    ax.plot([0, bar_m], [-rows * cell_h - 0.15 * cell_h] * 2, color="black", linewidth=2)
    ax.text(bar_m / 2, -rows * cell_h - 0.25 * cell_h, f"{bar_m:g} m", ha="center", va="top", fontsize=FONT_PT)
    ax.set_aspect("equal")
    ax.set_xlim(0, cols * cell_w)
    ax.set_ylim(-rows * cell_h - 0.45 * cell_h, 0)
    ax.set_axis_off()
    ax.legend(loc="lower right", ncols=len(anchors_m), fontsize=FONT_PT, frameon=False)
    ax.set_title(
        "anchors in metres, one cell each (forward up, left to the left; n = samples assigned)", fontsize=FONT_PT + 1
    )
    return png_bytes(fig)


def _nice_length(limit: float) -> float:
    """The largest 1, 2 or 5 x 10^n not above ``limit`` (for scale bars)."""
    base = 10.0 ** math.floor(math.log10(limit))
    return max(m * base for m in (1, 2, 5) if m * base <= limit)


def anchor_usage_figure(usage: Mapping[str, np.ndarray], colours: Mapping[str, tuple]) -> bytes:
    """Samples per anchor id, stacked by dataset, with the even-use line (total / K)."""
    fig = _figure(11, 3.4)
    ax = fig.subplots()
    k = len(next(iter(usage.values())))
    bottom = np.zeros(k)
    for dataset, counts in usage.items():
        ax.bar(np.arange(k), counts, bottom=bottom, color=_colour(colours, dataset), label=dataset, width=0.85)
        bottom += counts
    ax.axhline(bottom.sum() / k, color="black", linewidth=0.8, linestyle="--", label="even use")
    _style(ax, "anchor usage", "anchor id", "samples")
    ax.set_xlim(-0.6, k - 0.4)
    ax.legend(fontsize=FONT_PT - 1, frameon=False, ncols=len(usage) + 1)
    return png_bytes(fig)


def normalization_figure(table: pl.DataFrame, colours: Mapping[str, tuple]) -> bytes:
    """Left: each dataset's scale s_d with its extent quantiles; right: clip rates."""
    fig = _figure(11, 3.4)
    left, right = fig.subplots(1, 2)
    names = table["dataset"].to_list()
    x = np.arange(len(names))
    left.bar(
        x, table["scale_m"].fill_null(0.0).to_numpy(), color=[_colour(colours, n) for n in names], label="scale s_d"
    )
    for col, marker in (("extent_q50_m", "o"), ("extent_q99_m", "^")):
        left.scatter(
            x,
            table[col].fill_null(np.nan).to_numpy(),
            marker=marker,
            color="black",
            zorder=3,
            s=18,
            label=col.removeprefix("extent_").removesuffix("_m") + " of extent",
        )
    left.set_xticks(x, names)
    _style(left, "normalisation scale per dataset", "", "metres")
    left.legend(fontsize=FONT_PT - 1, frameon=False)
    w = 0.38
    right.bar(x - w / 2, table["clip_rate"].fill_null(0.0).to_numpy(), w, color="#4c72b0", label="clip rate (stats)")
    right.bar(
        x + w / 2, table["clipped_sample_share"].fill_null(0.0).to_numpy(), w, color="#dd8452", label="clipped samples"
    )
    right.set_xticks(x, names)
    _style(right, "share of targets clipped to [-1, 1]", "", "share")
    _share_axis(right)
    right.legend(fontsize=FONT_PT - 1, frameon=False)
    return png_bytes(fig)


def _barh(ax, labels: Sequence[str], values: Sequence[float], colour: str, title: str, xlabel: str) -> None:
    bars = ax.barh(list(labels)[::-1], list(values)[::-1], color=colour)
    ax.bar_label(bars, [f"{v:g}" for v in list(values)[::-1]], fontsize=FONT_PT - 1, padding=2)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # counts
    _style(ax, title, xlabel)
    ax.margins(x=0.15)


def quarantine_figure(by_reason: pl.DataFrame, by_source: pl.DataFrame) -> bytes:
    """Left: rows per stage:reason; right: rows per source (largest TOP_BARS)."""
    per_source = (
        by_source.group_by("source").agg(pl.col("rows").sum()).sort(["rows", "source"], descending=[True, False])
    )
    n = max(by_reason.height, min(per_source.height, TOP_BARS))
    fig = _figure(11, max(2.6, 1.0 + 0.24 * n))
    left, right = fig.subplots(1, 2)
    _barh(
        left,
        [f"{s}: {r}" for s, r in by_reason.select("stage", "reason").iter_rows()],
        by_reason["rows"].to_list(),
        "#c44e52",
        "quarantined rows by stage: reason",
        "rows",
    )
    top = per_source.head(TOP_BARS)
    more = f" (top {TOP_BARS} of {per_source.height})" if per_source.height > TOP_BARS else ""
    _barh(right, top["source"].to_list(), top["rows"].to_list(), "#8172b3", f"quarantined rows by source{more}", "rows")
    return png_bytes(fig)


def interventions_figure(by_robot: pl.DataFrame, count_column: str, label: str, durations: pl.DataFrame) -> bytes:
    """Left: ``count_column`` (``label``) per robot instance (largest TOP_BARS); right: duration histogram."""
    top = by_robot.sort([count_column, "robot_instance"], descending=[True, False]).head(TOP_BARS)
    fig = _figure(11, max(3.0, 1.0 + 0.24 * top.height))
    left, right = fig.subplots(1, 2)
    more = f" (top {TOP_BARS} of {by_robot.height})" if by_robot.height > TOP_BARS else ""
    _barh(
        left,
        top["robot_instance"].to_list(),
        top[count_column].to_list(),
        "#55a868",
        f"{label} per robot{more}",
        "interventions",
    )
    edges = np.append(durations["lo_s"].to_numpy(), durations["hi_s"][-1])
    right.stairs(durations["count"].to_numpy(), edges, fill=True, color="#55a868")
    _zoom_to_counts(right, durations, "lo_s", "hi_s")
    right.yaxis.set_major_locator(MaxNLocator(integer=True))
    _style(right, f"{label}: durations", "duration (s)", "interventions")
    return png_bytes(fig)


def coverage_figure(table: pl.DataFrame, threshold: float, colours: Mapping[str, tuple]) -> bytes:
    """Per dataset a bar of its episodes' mean view coverage, a dot at the least, and the build's
    threshold below which an episode's frames are quarantined (dashed); the axis is 0..1."""
    fig = _figure(11, max(1.6, 0.8 + 0.32 * table.height))
    ax = fig.subplots()
    names = table["dataset"].to_list()[::-1]
    ax.barh(names, table["mean_coverage"].to_numpy()[::-1], color=[_colour(colours, n) for n in names], label="mean")
    ax.scatter(table["min_coverage"].to_numpy()[::-1], names, color="black", zorder=3, s=16, label="least")
    ax.axvline(threshold, color="#c44e52", linestyle="--", linewidth=1, label=f"min_view_coverage {threshold:g}")
    ax.set_xlim(0, 1.0)
    _style(ax, "view coverage per dataset: share of the view's pixels that see the source image", "share of pixels")
    ax.legend(fontsize=FONT_PT - 1, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return png_bytes(fig)


def gallery_anchors_figure(anchors_m: Mapping[str, np.ndarray], colours: Mapping[str, tuple]) -> bytes:
    """The K anchors (K, 20, 3) in metres overlaid in one small top-view panel per dataset (at its scale)."""
    return _top_view_panels(anchors_m, colours, (2.6, 2.9), 0.6, lambda dataset, k: f"{dataset}: {k} anchors")


def contact_sheet_figure(images: Sequence[np.ndarray], titles: Sequence[str], cols: int = 4) -> bytes:
    """Undistorted frames (RGB uint8, one size) tiled into one image at native resolution, each
    with its title above it (one axes: fast, and no resampling of the frames)."""
    h, w = images[0].shape[:2]
    rows = math.ceil(len(images) / cols)
    gap, title_px = 4, 18
    sheet = np.full((rows * (h + title_px + gap), cols * (w + gap), 3), 255, np.uint8)
    fig = _figure(sheet.shape[1] / DPI, sheet.shape[0] / DPI, layout=None)
    ax = fig.add_axes((0, 0, 1, 1))
    for i, (img, title) in enumerate(zip(images, titles)):
        top, left = (i // cols) * (h + title_px + gap) + title_px, (i % cols) * (w + gap)
        sheet[top : top + h, left : left + w] = img
        ax.text(left + w / 2, top - 4, title, ha="center", va="bottom", fontsize=FONT_PT - 1)
    ax.imshow(sheet, interpolation="nearest")
    ax.set_axis_off()
    return png_bytes(fig)
