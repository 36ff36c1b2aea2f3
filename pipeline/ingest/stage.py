"""Ingest stage: one source log -> episodes, 20 Hz timelines and quarantine rows.

Inputs: a :class:`SourceRef` (where the log is, its dataset-relative identity, dataset, robot
instance and calibration file) and the registries. Outputs (:class:`IngestResult`): an
``episodes`` table, one ``timeline`` table per episode and a ``quarantine`` table, all conforming
to ``schemas/``. Nothing raises for bad input: an unusable log yields no episodes and a quarantine
row naming the file and the reason. :func:`write_ingest_result` writes one result (both drivers,
``fleetdata ingest`` and the build, call it); :func:`merge_tables` merges the sources' tables.

Ids: ``episode_id`` = sha256 of (dataset, source identity, segment index), truncated to 16 hex;
``split`` = the source's own split when the spec gives it one (:attr:`SourceRef.split`), else a
seeded hash of the episode id, so adding logs never moves existing episodes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from fleetdata.pipeline.ingest.read_log import read_raw_log
from fleetdata.pipeline.ingest.timeline import EpisodeTimeline, TimelineConfig, build_timelines
from fleetdata.pipeline.logs import LogError
from fleetdata.schemas import layout
from fleetdata.schemas.problems import Problem, quarantine_rows, quarantine_table
from fleetdata.schemas.registry import DatasetDef, Embodiment
from fleetdata.schemas.sources import SourceRef
from fleetdata.schemas.validate import conform, schema_for
from fleetdata.storage.atomic import write_parquet_atomic
from fleetdata.storage.digest import tree_sha256

STAGE = "ingest"
STAGE_VERSION = "4"  # 2: the tick grid is phase-aligned to 20 Hz cameras; 3: the eval split; 4: absurd
# stamps and invalid GPS fixes are skipped with a row (absurd_stamp, bad_gps_fix; healthy logs unchanged)
# The episodes and quarantine merges (:func:`merge_tables` in source order) concatenate tables as
# they are: bump when what they write for the same inputs changes.
MERGE_VERSION = "1"


@dataclass(frozen=True)
class SplitConfig:
    """Shares of episodes per split (train takes the rest), and the seed of the hash that assigns them."""

    seed: int = 0
    val: float = 0.1
    test: float = 0.1
    eval: float = 0.1

    def __post_init__(self) -> None:
        shares = {"val": self.val, "test": self.test, "eval": self.eval}
        if any(not 0.0 <= v <= 1.0 for v in shares.values()) or sum(shares.values()) > 1.0:
            raise ValueError(f"split shares must lie in [0, 1] and sum to at most 1, got {shares}")


@dataclass(frozen=True)
class IngestResult:
    episodes: pa.Table
    timelines: dict[str, pa.Table]
    quarantine: pa.Table
    summary: dict = field(default_factory=dict)


def episode_id(dataset: str, source: str, segment_index: int) -> str:
    return hashlib.sha256(f"{dataset}\0{source}\0{segment_index}".encode()).hexdigest()[:16]


def split_of(ep_id: str, cfg: SplitConfig) -> str:
    """The episode's split: a uniform u in [0, 1) from a seeded hash of its id falls in test, val, eval
    or train, in that order of intervals. It depends on the id alone, so adding data moves no episode;
    growing the eval share takes episodes from train only."""
    u = int.from_bytes(hashlib.sha256(f"{cfg.seed}:{ep_id}".encode()).digest()[:8], "big") / 2**64
    for split, upper in (("test", cfg.test), ("val", cfg.test + cfg.val), ("eval", cfg.test + cfg.val + cfg.eval)):
        if u < upper:
            return split
    return "train"


def calibration_id(path: Path, source: str) -> str:
    """Hash of a calibration file: of its canonical JSON (key order and whitespace do not matter)
    when it is JSON, else of its bytes (YAML formats). LogError('bad_calibration') when unreadable."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogError("bad_calibration", f"{source}: cannot read calibration {path}: {exc}") from exc
    try:
        return hashlib.sha256(json.dumps(json.loads(data), sort_keys=True).encode()).hexdigest()
    except (ValueError, RecursionError):  # not JSON: the YAML formats the video stage also reads
        return hashlib.sha256(data).hexdigest()


def _quarantine(ref: SourceRef, problems: list[Problem]) -> pa.Table:
    return quarantine_table(quarantine_rows(ref.source, STAGE, ((None, p) for p in problems)))


def _timeline_table(ep_id: str, ep: EpisodeTimeline) -> pa.Table:
    n = ep.n_ticks
    lat = pa.array(ep.lat_deg, mask=np.isnan(ep.lat_deg))
    lon = pa.array(ep.lon_deg, mask=np.isnan(ep.lon_deg))
    return conform(
        pa.table(
            {
                "episode_id": [ep_id] * n,
                "tick": np.arange(n, dtype=np.int32),
                "t_ns": ep.t_ns,
                "x_m": ep.x_m,
                "y_m": ep.y_m,
                "yaw_rad": ep.yaw_rad,
                "v_mps": ep.v_mps,
                "w_radps": ep.w_radps,
                "lat_deg": lat,
                "lon_deg": lon,
                "control_mode": ep.control_mode,
                "frame_index": ep.frame_index,
                "frame_offset_ns": ep.frame_offset_ns,
                "valid": ep.valid,
            }
        ),
        "timeline",
    )


def ingest_log(
    ref: SourceRef,
    datasets: dict[str, DatasetDef],
    embodiments: dict[str, Embodiment],
    timeline_cfg: TimelineConfig = TimelineConfig(),
    split_cfg: SplitConfig = SplitConfig(),
) -> IngestResult:
    """Ingest one log; never raises for bad input (see module docstring)."""
    ds = datasets[ref.dataset]
    emb = embodiments[ds.embodiment]
    empty = conform(pa.Table.from_pylist([], schema=schema_for("episodes")), "episodes")
    # Local paths, as a task gets them (dags.tasks); SourceRef also allows them as strings.
    path = Path(ref.path)
    calibration = None if ref.calibration is None else Path(ref.calibration)
    try:
        if not path.exists():
            raise LogError("unreadable_file", f"{ref.source}: {path} does not exist (or is a broken link)")
        cal_id = ""
        if ds.camera is not None and ds.camera.calibration == "per_instance":
            if calibration is None or not calibration.is_file():
                raise LogError(
                    "missing_calibration",
                    f"{ref.source}: no calibration for robot {ref.robot_instance!r} (looked for {calibration})",
                )
            cal_id = calibration_id(calibration, ref.source)
        try:
            digest = tree_sha256(path)
        except OSError as exc:
            raise LogError("unreadable_file", f"{ref.source}: cannot read {path}: {exc}") from exc
        raw = read_raw_log(path, ds, ref.source, ref.robot_instance, digest)
    except LogError as err:
        q = _quarantine(ref, [Problem(err.reason, err.detail)])
        return IngestResult(
            empty,
            {},
            q,
            {"source": ref.source, "dataset": ds.name, "episodes": 0, "ticks": 0, "hours": 0.0, "quarantined": 1},
        )
    result = build_timelines(raw, emb.max_speed_mps, emb.max_yaw_rate_radps, timeline_cfg)
    timelines: dict[str, pa.Table] = {}
    rows: list[dict[str, Any]] = []
    for ep in result.episodes:
        ep_id = episode_id(ds.name, ref.source, ep.segment_index)
        timelines[ep_id] = _timeline_table(ep_id, ep)
        rows.append(
            {
                "episode_id": ep_id,
                "dataset": ds.name,
                "dataset_id": ds.id,
                "embodiment_id": emb.id,
                "robot_instance": ref.robot_instance,
                "source": ref.source,
                "source_sha256": digest,
                "segment_index": ep.segment_index,
                "t_start_ns": ep.t_start_ns,
                "n_ticks": ep.n_ticks,
                "duration_s": ep.n_ticks * timeline_cfg.tick_ns / 1e9,
                "camera_rate_hz": result.camera_rate_hz,
                "odom_rate_hz": result.odom_rate_hz,
                "stamp_source": raw.stamp_source,
                "frame_tolerance_ns": result.frame_tolerance_ns,
                "has_gps": bool(np.isfinite(ep.lat_deg).any()),
                "has_control_mode": bool((ep.control_mode >= 0).any()),
                "has_plan": "plan" in raw.topics,
                "calibration_id": cal_id,
                "split": ref.split or split_of(ep_id, split_cfg),
            }
        )
    episodes = conform(pa.Table.from_pylist(rows, schema=schema_for("episodes")), "episodes") if rows else empty
    q = _quarantine(ref, result.problems)
    summary = {
        "source": ref.source,
        "dataset": ds.name,
        "episodes": len(rows),
        "ticks": int(sum(r["n_ticks"] for r in rows)),
        "hours": sum(r["duration_s"] for r in rows) / 3600,
        "quarantined": q.num_rows,
    }
    return IngestResult(episodes, timelines, q, summary)


def merge_tables(tables: Sequence[pa.Table], table_name: str) -> pa.Table:
    """Concatenate per-source tables of one schema, in the order given (an empty table when there
    are none)."""
    if not tables:
        return conform(pa.Table.from_pylist([], schema=schema_for(table_name)), table_name)
    return conform(pa.concat_tables(tables), table_name)


def write_ingest_result(result: IngestResult, out_dir: Path, source: str | None = None) -> list[tuple[str, str, int]]:
    """Write one source's result under ``out_dir`` (paths in :mod:`fleetdata.schemas.layout`): its
    timelines, and with ``source`` (its :func:`~fleetdata.schemas.layout.source_slug`) its episodes and
    quarantine parts, which the build merges later (``fleetdata ingest`` merges them in memory).
    Returns ``(path, kind, rows)`` of each file written, paths relative to ``out_dir``."""
    written = []
    for ep_id, table in sorted(result.timelines.items()):
        rel = layout.TIMELINE.format(episode_id=ep_id)
        write_parquet_atomic(table, out_dir / rel)
        written.append((rel, "timeline", table.num_rows))
    if source is not None:
        for template, kind, table in (
            (layout.INGEST_EPISODES, "episodes", result.episodes),
            (layout.INGEST_QUARANTINE, "quarantine", result.quarantine),
        ):
            rel = template.format(source=source)
            write_parquet_atomic(table, out_dir / rel)
            written.append((rel, kind, table.num_rows))
    return written
