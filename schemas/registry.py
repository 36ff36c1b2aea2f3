"""Typed access to the embodiment and dataset registries (``schemas/*.yaml``).

Ids come from the registry files, never from sort order; loading checks that ids are unique,
names are unique, and every dataset names a known embodiment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import yaml


class RegistryError(ValueError):
    """A registry file is malformed or inconsistent."""


@dataclass(frozen=True)
class Embodiment:
    id: int
    name: str
    description: str
    max_speed_mps: float
    max_yaw_rate_radps: float


@dataclass(frozen=True)
class CameraDef:
    model: str
    rate_hz: float
    encoding: str
    calibration: str
    view_hfov_deg: float | None = None  # the 352x128 view's field of view (None: derived per camera)


@dataclass(frozen=True)
class NormalizationDef:
    quantile: float
    scale_m: float | None = None


@dataclass(frozen=True)
class DatasetDef:
    name: str
    id: int
    adapter: str
    embodiment: str
    topics: dict[str, tuple[str, ...]] = field(default_factory=dict)
    camera: CameraDef | None = None
    normalization: NormalizationDef = NormalizationDef(quantile=0.95)
    tf_frames: tuple[str, str] | None = None  # (parent, child) when odometry comes from a tf topic


def _read_yaml(path: Path | None, default_name: str) -> dict:
    if path is None:
        text = resources.files("schemas").joinpath(default_name).read_text()
        where = f"schemas/{default_name}"
    else:
        text, where = Path(path).read_text(), str(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RegistryError(f"{where}: invalid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise RegistryError(f"{where}: expected a mapping at top level")
    return data


def load_embodiments(path: Path | None = None) -> dict[str, Embodiment]:
    """Embodiments by name, from ``path`` or the packaged ``schemas/embodiments.yaml``."""
    data = _read_yaml(path, "embodiments.yaml")
    out: dict[str, Embodiment] = {}
    seen_ids: set[int] = set()
    for row in data.get("embodiments", []):
        try:
            emb = Embodiment(**row)
        except TypeError as exc:
            raise RegistryError(f"embodiment entry {row!r}: {exc}") from exc
        if emb.id in seen_ids or emb.name in out:
            raise RegistryError(f"embodiment id {emb.id} or name {emb.name!r} is used twice")
        seen_ids.add(emb.id)
        out[emb.name] = emb
    return out


def load_datasets(path: Path | None = None, embodiments: dict[str, Embodiment] | None = None
                  ) -> dict[str, DatasetDef]:
    """Dataset definitions by name, checked against the embodiment registry."""
    embodiments = load_embodiments() if embodiments is None else embodiments
    data = _read_yaml(path, "datasets.yaml")
    out: dict[str, DatasetDef] = {}
    seen_ids: dict[int, str] = {}
    for name, row in (data.get("datasets") or {}).items():
        try:
            ds = DatasetDef(
                name=name, id=int(row["id"]), adapter=row["adapter"], embodiment=row["embodiment"],
                topics={role: tuple(names) for role, names in (row.get("topics") or {}).items()},
                camera=CameraDef(**row["camera"]) if row.get("camera") else None,
                normalization=NormalizationDef(**(row.get("normalization") or {"quantile": 0.95})),
            )
        except (KeyError, TypeError) as exc:
            raise RegistryError(f"dataset {name!r}: malformed entry ({exc})") from exc
        if ds.id in seen_ids:
            raise RegistryError(f"dataset id {ds.id} used by both {seen_ids[ds.id]!r} and {name!r}")
        if ds.embodiment not in embodiments:
            raise RegistryError(f"dataset {name!r} names unknown embodiment {ds.embodiment!r}")
        seen_ids[ds.id] = name
        out[name] = ds
    return out
