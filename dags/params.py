"""The ``params:`` section of a build spec, checked before any task runs.

Each section the stages take (``dags.graph``'s ``params_key``s) is a mapping of the fields of that
stage's config: ``timeline`` (:class:`TimelineConfig`), ``split`` (:class:`SplitConfig`),
``labels`` (:class:`LabelConfig`), ``preferences`` (:class:`PreferenceConfig`), ``video``
(:class:`VideoConfig`), ``anchors`` (``k``, ``seed``, ``sample_size``), ``shards``
(``chunk_targets``, ``shard_bytes``); and ``product``, a product's name. :func:`check_params`
refuses an unknown section or key, a value of the wrong type, a number that is not finite or out
of its range, and whatever the config's own ``__post_init__`` refuses, each as a
:class:`ParamError` whose one-line message names the parameter (``params.split.val``). Without
this, a bad value is accepted and then fails every task of its stage.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping

from fleetdata.anchors.kmeans import DEFAULT_K
from fleetdata.pipeline.ingest.stage import SplitConfig
from fleetdata.pipeline.ingest.timeline import TimelineConfig
from fleetdata.pipeline.labels.stage import LabelConfig
from fleetdata.pipeline.preferences.stage import PreferenceConfig
from fleetdata.pipeline.shards.groups import DEFAULT_GROUPS
from fleetdata.pipeline.shards.stage import ShardConfig
from fleetdata.pipeline.video.stage import VideoConfig

PRODUCT_NAMES = ("pretrain", "fleet_sft", "preferences")  # dags.graph.PRODUCTS (tests check they agree)


class ParamError(ValueError):
    """A build spec's parameter is unknown, mistyped or out of range (one-line message)."""


@dataclasses.dataclass(frozen=True)
class _Anchors:
    k: int = DEFAULT_K
    seed: int = 0
    sample_size: int | None = None


@dataclasses.dataclass(frozen=True)
class _Shards:
    chunk_targets: int = ShardConfig.chunk_targets
    shard_bytes: int = ShardConfig.shard_bytes
    groups: int = DEFAULT_GROUPS

    def __post_init__(self) -> None:
        ShardConfig(self.chunk_targets, self.shard_bytes)  # its range checks


SECTIONS: dict[str, type] = {
    "timeline": TimelineConfig,
    "split": SplitConfig,
    "labels": LabelConfig,
    "preferences": PreferenceConfig,
    "video": VideoConfig,
    "anchors": _Anchors,
    "shards": _Shards,
}
# Closed ranges (None: unbounded) of the fields that have one beyond "finite"; every other number
# of a section is >= 0 unless it is a seed.
_RANGES: dict[str, tuple[float | None, float | None]] = {
    "split.val": (0, 1),
    "split.test": (0, 1),
    "split.eval": (0, 1),
    "split.seed": (None, None),
    "anchors.seed": (None, None),
    "anchors.k": (1, None),
    "anchors.sample_size": (1, None),
    "video.jpeg_quality": (1, 100),
    "video.min_view_coverage": (0, 1),
    "shards.chunk_targets": (1, None),
    "shards.shard_bytes": (1, None),
    "shards.groups": (1, None),
    "timeline.tick_ns": (1, None),
    "timeline.max_odom_gap_ns": (1, None),
    "timeline.odom_gap_periods": (1e-9, None),
    "timeline.min_ticks": (1, None),
    "timeline.teleport_margin": (1e-9, None),
    "timeline.gps_max_gap_ns": (1, None),
    "timeline.phase_align_min_hz": (1e-9, None),
    "timeline.phase_candidates": (1, None),
    "timeline.phase_probe_ticks": (1, None),
    "labels.goal_horizon_s": (1e-9, None),
    "labels.gps_window_s": (1e-9, None),
    "labels.gps_min_ticks": (1, None),
    "labels.gps_min_goal_share": (0, 1),
}


def check_params(params: object) -> dict:
    """``params`` checked (see the module docstring); returns it as a dict. Raises ParamError."""
    if params is None:
        return {}
    if not isinstance(params, Mapping):
        raise ParamError(f"params must be a mapping of sections ({', '.join(['product', *SECTIONS])})")
    for name, section in params.items():
        if name == "product":
            if section not in PRODUCT_NAMES:
                raise ParamError(f"params.product: {section!r} is not a product ({', '.join(PRODUCT_NAMES)})")
            continue
        if name not in SECTIONS:
            raise ParamError(f"params.{name}: unknown section (known: {', '.join(['product', *SECTIONS])})")
        _check_section(name, section, SECTIONS[name])
    return dict(params)


def _check_section(name: str, section: object, config: type) -> None:
    if section is None:
        return
    if not isinstance(section, Mapping):
        raise ParamError(f"params.{name} must be a mapping of parameters, got {type(section).__name__}")
    fields = {f.name: f for f in dataclasses.fields(config)}
    hints = typing.get_type_hints(config)
    for key, value in section.items():
        where = f"params.{name}.{key}"
        if key not in fields:
            raise ParamError(f"{where}: unknown parameter (known: {', '.join(fields)})")
        _check_value(where, value, hints[key], _RANGES.get(f"{name}.{key}", (0, None)))
    try:
        config(**section)  # the config's own cross-field checks (split shares' sum, offsets' order ...)
    except (ValueError, TypeError) as exc:
        raise ParamError(f"params.{name}: {' '.join(str(exc).split())}") from None


def _check_value(where: str, value: object, hint: object, bounds: tuple[float | None, float | None]) -> None:
    """``value`` against the field's type ``hint`` (int, float, bool, str, ``X | None``,
    ``tuple[int, ...]``) and its numbers against ``bounds``."""
    args = typing.get_args(hint)
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        if value is None and type(None) in args:
            return
        hint = next(a for a in args if a is not type(None))
        args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, list | tuple) or not value:
            raise ParamError(f"{where}: must be a non-empty list, got {value!r}")
        for i, item in enumerate(value):
            _check_value(f"{where}[{i}]", item, args[0], bounds)
        return
    if hint is bool or hint is str:
        if not isinstance(value, hint):
            raise ParamError(f"{where}: must be {'true or false' if hint is bool else 'a string'}, got {value!r}")
        return
    # bool is an int to Python, not to a spec's reader; YAML reads 1e9 as a string.
    if isinstance(value, bool) or not isinstance(value, int if hint is int else int | float):
        raise ParamError(f"{where}: must be {'an integer' if hint is int else 'a number'}, got {value!r}")
    if not math.isfinite(value):
        raise ParamError(f"{where}: must be finite, got {value!r}")
    low, high = bounds
    if (low is not None and value < low) or (high is not None and value > high):
        span = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ParamError(f"{where}: must be {span}, got {value!r}")
