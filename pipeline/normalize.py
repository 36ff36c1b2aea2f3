"""Normalize stage: mergeable trajectory statistics, per-dataset scale factors, and the per-episode
pass that turns raw labels into ``samples`` rows.

Three steps, so that a reduction over all episodes never forces existing rows to change:

1. Per episode (inside the labels task): :func:`stats_partial` over the episode's *targets* (its
   samples' ``traj_m`` minus reversing ones; metres / radians, robot frame at t) gives a
   :class:`StatsPartial` (JSON form: :func:`partial_to_json` / :func:`partial_from_json`).
2. Reduction: :func:`merge_stats` (per dataset and overall), :func:`compute_scales` (one scale
   s_d per dataset), :func:`write_normalization_json` (``stats/normalization.json``, with a
   ``key`` hashing the input episodes' ids and input hashes, the parameters and the scales' origin).
3. Per episode: :func:`normalize_samples` adds ``traj_norm`` (dx/s_d, dy/s_d clipped to [-1, 1];
   dθ/π, not clipped), ``scale_m`` and ``clipped``; :func:`write_samples` validates and writes
   ``samples/<episode_id>.parquet`` atomically.

Statistics, per waypoint step (20) and dimension (dx, dy, dθ): count, mean, population std
(Chan et al.'s parallel update of count/mean/M2), min, max, q01, q99. Quantiles come from sparse
fixed-width histograms (bin k holds (k·w, (k+1)·w]; ``xy_bin_m`` = 1 cm, ``yaw_bin_rad`` =
5 mrad); a quantile is the upper edge of the bin holding the order statistic ceil(q·n), so at
most one bin above it. Counts, extrema and histograms merge exactly, so quantiles and scales do
not depend on the order or grouping of merges; mean/std agree to floating-point rounding, and
:func:`merge_partials` folds in a canonical order, so the same set of partials gives the same bytes.

Scale: a target's extent is max over its 20 waypoints of max(|dx|, |dy|) (the L∞ norm, because
clipping is per coordinate: a target is clipped exactly when its extent exceeds s_d, so the clip
rate is at most 1 − quantile). s_d is the dataset's ``normalization.quantile`` of the extent
histogram (1 mm bins) of its *train* targets (schemas.tables.FITTED_SPLITS: no val, eval or test
target feeds a scale), a deterministic function of that set, unless ``normalization.scale_m`` in
``schemas/datasets.yaml`` sets it (``scale_source: "config"``). A dataset with targets but none in
train has nothing to fit on without leaking: it takes its embodiment's horizon reach, the
registry's ``max_speed_mps`` times the 4 s horizon (``scale_source: "embodiment_reach"``), a bound
no target exceeds, from the registry alone, until train episodes give it a data scale.
A data scale is *frozen*: when the previous ``normalization.json`` holds a data scale for the
dataset made with the same parameters, it is reused (``frozen: true``, ``computed_from`` names
the episode set it came from) and the current data's own value is reported as ``data_scale_m``
with the clip rate, so adding episodes never changes existing rows; ``refreeze`` recomputes the
named datasets, a deliberate change of all their rows.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from fleetdata.schemas.registry import DatasetDef
from fleetdata.schemas.tables import FITTED_SPLITS, HORIZON_TICKS, HORIZON_WAYPOINTS, SAMPLES, TICK_HZ
from fleetdata.schemas.trajectory import exceeds_scale, normalize_traj
from fleetdata.schemas.validate import conform
from fleetdata.storage.atomic import write_json_atomic, write_parquet_atomic

STAGE_VERSION = "1"
NORMALIZED_FIELDS = ("traj_norm", "scale_m", "clipped")
RAW_SAMPLES = pa.schema(
    [f for f in SAMPLES if f.name not in NORMALIZED_FIELDS],
    metadata={**SAMPLES.metadata, b"fleetdata.table": b"samples_raw"},
)
N_CHANNELS = HORIZON_WAYPOINTS * 3
EXTENT = "max over waypoints of max(|dx|, |dy|)"


class ScaleError(ValueError):
    """A dataset's scale cannot be determined (no data and no config, or a degenerate value)."""


@dataclass(frozen=True)
class NormalizeConfig:
    """Histogram resolutions (quantiles are exact to one bin) and the smallest acceptable data scale."""

    xy_bin_m: float = 0.01
    yaw_bin_rad: float = 0.005
    extent_bin_m: float = 0.001
    min_scale_m: float = 0.1

    def channel_bins(self) -> np.ndarray:
        return np.tile([self.xy_bin_m, self.xy_bin_m, self.yaw_bin_rad], HORIZON_WAYPOINTS)


@dataclass(frozen=True)
class SparseHistogram:
    """Counts of values in fixed-width bins ``(k·width, (k+1)·width]``; only non-empty bins are
    stored (``idx`` sorted, unique), so the range is unbounded and merging is exact."""

    width: float
    idx: np.ndarray
    count: np.ndarray

    @staticmethod
    def of(values: np.ndarray, width: float) -> SparseHistogram:
        k = np.ceil(np.asarray(values, np.float64) / width).astype(np.int64) - 1
        idx, count = np.unique(k, return_counts=True)
        return SparseHistogram(width, idx, count.astype(np.int64))

    @property
    def n(self) -> int:
        return int(self.count.sum())

    @staticmethod
    def merge_all(hists: Sequence[SparseHistogram]) -> SparseHistogram:
        """Exact sum of histograms of one bin width (one pass, whatever their number)."""
        widths = {h.width for h in hists}
        if len(widths) != 1:
            raise ValueError(f"histograms with bin widths {sorted(widths)} cannot merge")
        idx, inv = np.unique(np.concatenate([h.idx for h in hists]), return_inverse=True)
        count = np.bincount(inv, weights=np.concatenate([h.count for h in hists]), minlength=len(idx))
        return SparseHistogram(widths.pop(), idx, count.astype(np.int64))

    def quantile(self, q: float) -> float | None:
        """Upper edge of the bin holding the order statistic ceil(q·n) (1-based); None if empty."""
        n = self.n
        if n == 0:
            return None
        rank = min(n, max(1, math.ceil(q * n)))
        k = int(self.idx[np.searchsorted(np.cumsum(self.count), rank)])
        return round((k + 1) * self.width, 12)  # a bin edge, without float noise like 2.3000000000000003

    def share_above(self, edge: float) -> float | None:
        """Share of values in bins entirely above ``edge`` (exact when ``edge`` is a bin edge)."""
        n = self.n
        if n == 0:
            return None
        lower = np.round(self.idx * self.width, 12)
        return float(self.count[lower >= edge - 1e-9 * self.width].sum() / n)

    def to_json(self) -> dict:
        return {"width": self.width, "idx": self.idx.tolist(), "count": self.count.tolist()}

    @staticmethod
    def from_json(d: Mapping) -> SparseHistogram:
        return SparseHistogram(float(d["width"]), np.asarray(d["idx"], np.int64), np.asarray(d["count"], np.int64))


@dataclass(frozen=True)
class StatsPartial:
    """Mergeable statistics of a set of target trajectories (one episode, a dataset, or all).

    ``inputs``: sorted (episode_id, input_sha256) pairs it covers; ``counts``: label counters
    (summed on merge); per channel (waypoint-major, [dx, dy, dθ]): ``n``, ``mean``, ``m2``
    (sum of squared deviations), ``min``, ``max``, ``hist``; ``extent``: histogram of the L∞ extent.
    ``dataset`` / ``dataset_id`` are None for a merge across datasets.
    """

    dataset: str | None
    dataset_id: int | None
    inputs: tuple[tuple[str, str], ...]
    counts: dict[str, int]
    n: int
    mean: np.ndarray
    m2: np.ndarray
    min: np.ndarray
    max: np.ndarray
    hist: tuple[SparseHistogram, ...]
    extent: SparseHistogram
    params: dict  # statistics version and bin widths: only equal params merge


def traj_extent_m(traj_m: np.ndarray) -> np.ndarray:
    """L∞ extent per target of ``traj_m`` shaped (m, 60): max over waypoints of max(|dx|, |dy|)."""
    xy = np.asarray(traj_m, np.float64).reshape(len(traj_m), HORIZON_WAYPOINTS, 3)[:, :, :2]
    return np.abs(xy).max(axis=(1, 2)) if len(traj_m) else np.zeros(0)


def stats_partial(
    traj_m: np.ndarray,
    dataset: str,
    dataset_id: int,
    inputs: Iterable[tuple[str, str]],
    counts: Mapping[str, int],
    cfg: NormalizeConfig = NormalizeConfig(),
) -> StatsPartial:
    """One pass over target trajectories ``traj_m`` (m, 60) as stored (float32 values, in metres
    and radians, robot frame at t)."""
    x = np.asarray(traj_m, np.float64).reshape(-1, N_CHANNELS)
    n = len(x)
    mean = x.mean(axis=0) if n else np.zeros(N_CHANNELS)
    bins = cfg.channel_bins()
    return StatsPartial(
        dataset,
        int(dataset_id),
        tuple(sorted(inputs)),
        dict(counts),
        n,
        mean,
        ((x - mean) ** 2).sum(axis=0),
        x.min(axis=0) if n else np.full(N_CHANNELS, np.inf),
        x.max(axis=0) if n else np.full(N_CHANNELS, -np.inf),
        tuple(SparseHistogram.of(x[:, c], float(bins[c])) for c in range(N_CHANNELS)),
        SparseHistogram.of(traj_extent_m(x), cfg.extent_bin_m),
        _params(cfg),
    )


def _params(cfg: NormalizeConfig) -> dict:
    """What makes partials mergeable: the same statistics version and histogram bins."""
    return {
        "version": STAGE_VERSION,
        "xy_bin_m": cfg.xy_bin_m,
        "yaw_bin_rad": cfg.yaw_bin_rad,
        "extent_bin_m": cfg.extent_bin_m,
    }


def _chan(
    a: tuple[int, np.ndarray, np.ndarray], b: tuple[int, np.ndarray, np.ndarray]
) -> tuple[int, np.ndarray, np.ndarray]:
    """Chan et al.'s parallel update of (count, mean, M2)."""
    (na, ma, m2a), (nb, mb, m2b) = a, b
    n = na + nb
    if n == 0:
        return a
    delta = mb - ma
    return n, ma + delta * (nb / n), m2a + m2b + delta**2 * (na * nb / n)


def merge_partials(partials: Iterable[StatsPartial]) -> StatsPartial:
    """One partial covering all of ``partials``. Moments are folded in a canonical order (by
    covered inputs), so any ordering of the same partials gives bit-identical results; counts,
    extrema and histograms merge exactly."""
    ps = sorted(partials, key=lambda p: p.inputs)
    if not ps:
        raise ValueError("nothing to merge")
    if any(p.params != ps[0].params for p in ps):
        raise ValueError(f"partials with different parameters cannot merge: {sorted({str(p.params) for p in ps})}")
    moments = (ps[0].n, ps[0].mean, ps[0].m2)
    for p in ps[1:]:
        moments = _chan(moments, (p.n, p.mean, p.m2))
    names = {(p.dataset, p.dataset_id) for p in ps}
    dataset, dataset_id = names.pop() if len(names) == 1 else (None, None)
    counts: dict[str, int] = {}
    for p in ps:
        for k, v in p.counts.items():
            counts[k] = counts.get(k, 0) + v
    return StatsPartial(
        dataset,
        dataset_id,
        tuple(sorted(i for p in ps for i in p.inputs)),
        dict(sorted(counts.items())),
        *moments,
        np.min([p.min for p in ps], axis=0),
        np.max([p.max for p in ps], axis=0),
        tuple(SparseHistogram.merge_all([p.hist[c] for p in ps]) for c in range(N_CHANNELS)),
        SparseHistogram.merge_all([p.extent for p in ps]),
        ps[0].params,
    )


@dataclass(frozen=True)
class MergedStats:
    per_dataset: dict[str, StatsPartial]
    overall: StatsPartial | None  # None: no partials


def merge_stats(partials: Iterable[StatsPartial]) -> MergedStats:
    """Per-dataset and overall merges of per-episode (or already merged) partials (none: empty)."""
    by: dict[str, list[StatsPartial]] = {}
    for p in partials:
        if p.dataset is None:
            raise ValueError("merge_stats takes per-dataset partials, not an overall merge")
        by.setdefault(p.dataset, []).append(p)
    per = {name: merge_partials(ps) for name, ps in sorted(by.items())}
    return MergedStats(per, merge_partials(per.values()) if per else None)


def summarize(p: StatsPartial) -> dict:
    """JSON-ready statistics, each a [waypoint][dx, dy, dθ] nested list (units m, m, rad)."""

    def grid(v) -> list:
        return np.asarray(v, dtype=object).reshape(HORIZON_WAYPOINTS, 3).tolist()

    empty = p.n == 0
    std = np.sqrt(p.m2 / p.n) if not empty else [None] * N_CHANNELS
    return {
        "count": p.n,
        "mean": grid(p.mean.tolist() if not empty else [None] * N_CHANNELS),
        "std": grid(np.asarray(std).tolist()),
        "min": grid(p.min.tolist() if not empty else [None] * N_CHANNELS),
        "max": grid(p.max.tolist() if not empty else [None] * N_CHANNELS),
        "q01": grid([h.quantile(0.01) for h in p.hist]),
        "q99": grid([h.quantile(0.99) for h in p.hist]),
        "extent_m": {q: p.extent.quantile(v) for q, v in (("q50", 0.5), ("q95", 0.95), ("q99", 0.99))},
    }


def partial_to_json(p: StatsPartial) -> dict:
    """Lossless JSON form of a partial (floats round-trip exactly)."""
    finite = lambda a: [v if math.isfinite(v) else None for v in a.tolist()]  # noqa: E731
    return {
        "dataset": p.dataset,
        "dataset_id": p.dataset_id,
        "inputs": [list(i) for i in p.inputs],
        "counts": p.counts,
        "n": p.n,
        "mean": p.mean.tolist(),
        "m2": p.m2.tolist(),
        "min": finite(p.min),
        "max": finite(p.max),
        "hist": [h.to_json() for h in p.hist],
        "extent": p.extent.to_json(),
        "params": p.params,
    }


def partial_from_json(d: Mapping) -> StatsPartial:
    arr = lambda v, empty: np.array([empty if x is None else x for x in v], np.float64)  # noqa: E731
    return StatsPartial(
        d["dataset"],
        d["dataset_id"],
        tuple(tuple(i) for i in d["inputs"]),
        dict(d["counts"]),
        int(d["n"]),
        np.asarray(d["mean"], np.float64),
        np.asarray(d["m2"], np.float64),
        arr(d["min"], np.inf),
        arr(d["max"], -np.inf),
        tuple(SparseHistogram.from_json(h) for h in d["hist"]),
        SparseHistogram.from_json(d["extent"]),
        dict(d["params"]),
    )


def inputs_sha256(inputs: Iterable[tuple[str, str]]) -> str:
    h = hashlib.sha256()
    for ep_id, digest in sorted(inputs):
        h.update(f"{ep_id}\0{digest}\n".encode())
    return h.hexdigest()


@dataclass(frozen=True)
class DatasetScale:
    """The scale s_d used for one dataset and where it came from.

    ``scale_source``: "config" (datasets.yaml ``scale_m``), "data" (quantile of the extent of its
    train targets) or "embodiment_reach" (no train targets: its embodiment's max speed x horizon);
    ``frozen``: a data scale reused from the previous normalization.json; ``computed_from``: the
    inputs hash of the episodes a data scale was computed from; ``data_scale_m``: what the current
    data alone gives; ``clip_rate``: share of current targets clipped under ``scale_m``.
    """

    dataset: str
    dataset_id: int
    scale_m: float
    scale_source: str
    frozen: bool
    computed_from: str | None
    scale_params: dict
    data_scale_m: float | None
    clip_rate: float | None

    def key(self) -> str:
        """Hash of what the normalised rows depend on (not the drift report): key the per-episode
        normalisation task by it, so adding data re-runs no existing episode."""
        used = [self.dataset_id, self.scale_m, self.scale_source, self.computed_from, self.scale_params]
        return hashlib.sha256(json.dumps(used, sort_keys=True).encode()).hexdigest()


def _scale_params(ds: DatasetDef, cfg: NormalizeConfig) -> dict:
    return {
        "quantile": ds.normalization.quantile,
        "extent": EXTENT,
        "extent_bin_m": cfg.extent_bin_m,
        "version": STAGE_VERSION,
        "fitted_on": list(FITTED_SPLITS),
    }


def horizon_reach_m(max_speed_mps: float) -> float:
    """The farthest a robot at ``max_speed_mps`` can get in the horizon (4 s), metres: a bound on
    every target's extent."""
    return max_speed_mps * HORIZON_TICKS / TICK_HZ


def compute_scales(
    merged: MergedStats,
    datasets: Mapping[str, DatasetDef],
    cfg: NormalizeConfig = NormalizeConfig(),
    previous: Mapping | None = None,
    refreeze: Collection[str] = (),
    reach_m: Mapping[str, float] | None = None,
) -> dict[str, DatasetScale]:
    """Scale per dataset present in ``merged`` (the train targets' stats): config override, else
    the frozen data scale from ``previous`` (a parsed normalization.json) when its parameters
    match, else computed now; and per dataset of ``reach_m`` (those with targets in no train
    episode: name -> its embodiment's horizon reach, metres) the config override, else that reach.
    A dataset without targets and without a configured or frozen scale gets no entry."""
    prev = (previous or {}).get("datasets", {})
    out: dict[str, DatasetScale] = {}
    for name, reach in sorted((reach_m or {}).items()):
        entry = datasets[name]
        configured = entry.normalization.scale_m
        scale = float(configured) if configured is not None else float(reach)
        source = "config" if configured is not None else "embodiment_reach"
        out[name] = DatasetScale(name, entry.id, scale, source, False, None, _scale_params(entry, cfg), None, None)
    for name, p in merged.per_dataset.items():
        ds = datasets.get(name)
        if ds is None or ds.id != p.dataset_id:
            raise ScaleError(
                f"dataset {name!r} (id {p.dataset_id}) does not match the registry "
                f"({'absent' if ds is None else f'id {ds.id}'})"
            )
        params = _scale_params(ds, cfg)
        data_scale = p.extent.quantile(ds.normalization.quantile)
        old = prev.get(name, {}).get("scale", {})
        if ds.normalization.scale_m is not None:
            scale, source, frozen, origin = float(ds.normalization.scale_m), "config", False, None
        elif (
            name not in refreeze
            and old.get("scale_source") == "data"
            and old.get("scale_params") == params
            and prev[name].get("dataset_id") == ds.id
        ):
            scale, source, frozen, origin = float(old["scale_m"]), "data", True, old["computed_from"]
        elif data_scale is None:
            continue  # no targets and nothing configured: no scale (scale_for says so if rows need one)
        else:
            scale, source, frozen, origin = data_scale, "data", False, inputs_sha256(p.inputs)
        if scale < cfg.min_scale_m:
            raise ScaleError(
                f"dataset {name!r}: scale {scale:.4f} m is below {cfg.min_scale_m} m "
                f"({p.n} targets); set normalization.scale_m in schemas/datasets.yaml"
            )
        out[name] = DatasetScale(
            name, ds.id, scale, source, frozen, origin, params, data_scale, p.extent.share_above(scale)
        )
    return out


def scale_for(scales: Mapping[str, DatasetScale], dataset: str) -> float:
    """The scale to pass to :func:`normalize_samples` for an episode of ``dataset``."""
    if dataset not in scales:
        raise ScaleError(
            f"dataset {dataset!r} has no scale: it has no trajectory targets to compute one from; "
            "set normalization.scale_m in schemas/datasets.yaml"
        )
    return scales[dataset].scale_m


def normalize_samples(raw: pa.Table, scale_m: float) -> pa.Table:
    """Raw labels (``RAW_SAMPLES``) -> ``samples`` rows: traj_norm = (dx/s, dy/s clipped to
    [-1, 1], dθ/π; :func:`fleetdata.schemas.trajectory.normalize_traj`), scale_m = s, clipped = some |dx| or
    |dy| / s > 1. Validated against SAMPLES."""
    traj = raw.column("traj_m").combine_chunks().flatten().to_numpy().astype(np.float64)
    traj = traj.reshape(raw.num_rows, HORIZON_WAYPOINTS, 3)
    clipped = exceeds_scale(traj, scale_m)
    norm = normalize_traj(traj, scale_m).astype(np.float32)
    table = raw.append_column("traj_norm", pa.FixedSizeListArray.from_arrays(norm.reshape(-1), N_CHANNELS))
    table = table.append_column("scale_m", pa.array(np.full(raw.num_rows, scale_m, np.float32)))
    table = table.append_column("clipped", pa.array(clipped, pa.bool_()))
    return conform(table, "samples")


def write_samples(table: pa.Table, path: Path) -> None:
    """Validate against SAMPLES, then write atomically (``samples/<episode_id>.parquet``)."""
    write_parquet_atomic(conform(table, "samples"), path)


def normalization_report(
    merged: MergedStats, scales: Mapping[str, DatasetScale], cfg: NormalizeConfig = NormalizeConfig()
) -> dict:
    """The content of ``stats/normalization.json``: the train targets' statistics per dataset and
    overall (``merged``), every scale, and ``fitted_on`` (the splits they saw); ``key`` hashes every
    input (episode ids and input hashes), the parameters, and where each scale came from. A dataset
    without train targets has no statistics (``stats: null``), nor has ``overall`` without any."""
    datasets = {}
    for name, p in merged.per_dataset.items():
        datasets[name] = {
            "dataset_id": p.dataset_id,
            "n_episodes": len(p.inputs),
            "inputs_sha256": inputs_sha256(p.inputs),
            "counts": p.counts,
            "scale": asdict(scales[name]) if name in scales else None,
            "stats": summarize(p),
        }
    for name, s in sorted(scales.items()):
        if name not in datasets:
            datasets[name] = {"dataset_id": s.dataset_id, "n_episodes": 0, "scale": asdict(s), "stats": None}
    params = {"version": STAGE_VERSION, **asdict(cfg)}
    provenance = {
        name: [s.scale_m, s.scale_source, s.computed_from, s.scale_params] for name, s in sorted(scales.items())
    }
    inputs = merged.overall.inputs if merged.overall is not None else ()
    key = hashlib.sha256(
        json.dumps({"inputs": inputs_sha256(inputs), "params": params, "scales": provenance}, sort_keys=True).encode()
    ).hexdigest()
    overall = None if merged.overall is None else {"counts": merged.overall.counts, "stats": summarize(merged.overall)}
    return {
        "key": key,
        "fitted_on": list(FITTED_SPLITS),
        "params": params,
        "inputs_sha256": inputs_sha256(inputs),
        "n_episodes": len(inputs),
        "datasets": datasets,
        "overall": overall,
    }


def write_normalization_json(
    path: Path, merged: MergedStats, scales: Mapping[str, DatasetScale], cfg: NormalizeConfig = NormalizeConfig()
) -> dict:
    """Write :func:`normalization_report` atomically (sorted keys: same content, same bytes)."""
    report = normalization_report(merged, scales, cfg)
    write_json_atomic(report, path)
    return report


def read_normalization_json(path: Path) -> dict | None:
    """A previous build's normalization.json (for frozen scales), or None if there is none."""
    return json.loads(path.read_text()) if path.is_file() else None
