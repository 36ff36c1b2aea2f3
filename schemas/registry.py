"""Typed access to the embodiment and dataset registries (``schemas/*.yaml``), and their user layers.

Ids come from the registry files, never from sort order; loading checks that ids are unique,
names are unique, every dataset names a known embodiment, adapter and topic roles, and no key is
unknown. A build's :class:`Registry` is the packaged one plus the user's entries (registry files
named by the spec, then the spec's own ``embodiments:`` / ``datasets:`` sections, in exactly the
packaged files' schema): a user entry overrides a packaged one of the same name and id, or adds a
new one with an id from ``USER_ID_MIN`` (1000) up; any other clash of ids or names is an error.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from fleetdata.schemas.bounded_yaml import YamlError, load_yaml, read_yaml
from fleetdata.schemas.tables import SPLITS
from fleetdata.schemas.view import VIEW_HFOV_RANGE_DEG, VIEW_PITCH_RANGE_DEG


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
    assumed_hfov_deg: float | None = None  # calibration 'none': the pinhole field of view assumed
    # The camera's pose on the robot base (CameraMount fields: x_m, y_m, z_m, roll_rad, pitch_rad,
    # yaw_rad), used when the calibration carries none (camera_info, Kalibr, assumed, most releases).
    mount: dict[str, float] | None = None
    view_pitch_down_deg: float | None = None  # the view's tilt below level (None: the view's default)


# The camera keys that place the camera on the robot and choose the view, not the lens: what a spec's
# source entry may set for its logs (a camera_info or Kalibr calibration carries no mount).
CAMERA_VIEW_KEYS = ("mount", "view_pitch_down_deg", "view_hfov_deg")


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
    context_stride: int = 1  # ticks between the 11 context frames (a slow camera: see DESIGN)
    heading: str = "pose"  # 'pose': yaw from the pose; 'travel': from the direction of travel (HEADINGS)
    split: str | None = None  # every episode of the dataset in this split (None: params.split's hash; dags.spec)


USER_ID_MIN = 1000  # ids from here up are the users' (build specs, user registry files)
# ROS containers and GNM folders, then one adapter per non-ROS release layout: each names its reader
# module pipeline/logs/releases/<adapter>.py (a new layout is that module, its name here and a dataset).
RELEASE_ADAPTERS = ("coda", "egowalk", "frodobots", "navsim", "physical_ai_av")
ADAPTERS = ("ros1_bag", "ros2_mcap", "gnm_folder", *RELEASE_ADAPTERS)
# release: the camera (and mount, where the release has one) comes from the release's own files,
# read by its adapter.
CALIBRATION_SOURCES = ("per_instance", "file", "none", "release")
TOPIC_ROLES = ("image", "video", "odom", "gps", "control_mode", "plan")
MOUNT_KEYS = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
_CAMERA_KEYS = tuple(f.name for f in fields(CameraDef))
# pose: the pose's own orientation is the robot's heading. travel: the pose's orientation is not the
# body's (a head-worn camera turns with the head), so heading is the direction of travel.
HEADINGS = ("pose", "travel")
_DATASET_KEYS = {
    "id",
    "adapter",
    "embodiment",
    "topics",
    "camera",
    "normalization",
    "tf_frames",
    "context_stride",
    "heading",
    "split",
}


@dataclass(frozen=True)
class Registry:
    """The embodiments and datasets one build uses: the packaged ones plus the user's."""

    datasets: dict[str, DatasetDef]
    embodiments: dict[str, Embodiment]

    def document(self) -> dict[str, Any]:
        """The registry in the registry files' own schema (JSON-ready; loads back with
        :func:`registry_from_document`)."""
        return {
            "embodiments": [asdict(e) for e in sorted(self.embodiments.values(), key=lambda e: e.id)],
            "datasets": {d.name: _dataset_document(d) for d in sorted(self.datasets.values(), key=lambda d: d.id)},
        }


def _dataset_document(ds: DatasetDef) -> dict[str, Any]:
    doc = asdict(ds)
    del doc["name"]
    doc["topics"] = {role: list(names) for role, names in ds.topics.items()}
    doc["tf_frames"] = list(ds.tf_frames) if ds.tf_frames else None
    return doc


def _read_yaml(path: Path | None, default_name: str) -> dict[str, Any]:
    try:  # the bounded loader: a user's registry file is as hostile as a spec
        if path is None:
            text = resources.files("fleetdata.schemas").joinpath(default_name).read_text()
            data = load_yaml(text, f"schemas/{default_name}")
        else:
            data = read_yaml(Path(path), "registry file")
    except YamlError as exc:
        raise RegistryError(str(exc)) from exc
    where = f"schemas/{default_name}" if path is None else str(path)
    if not isinstance(data, dict):
        raise RegistryError(f"{where}: expected a mapping at top level")
    return data


def _check_keys(entry: dict[str, Any], config: type, what: str) -> None:
    """``entry``'s keys against the dataclass ``config``'s fields: a RegistryError (``what`` names the
    entry) for an unknown key or a missing required one, instead of Python's TypeError."""
    known = [f.name for f in fields(config)]
    required = [f.name for f in fields(config) if f.default is MISSING and f.default_factory is MISSING]
    unknown = sorted(str(k) for k in entry if k not in known)
    if unknown:
        raise RegistryError(f"{what} has unknown key(s) {', '.join(unknown)} (known: {', '.join(known)})")
    missing = [k for k in required if k not in entry]
    if missing:
        raise RegistryError(f"{what} lacks {', '.join(missing)}")


def _embodiment(row: Any, where: str) -> Embodiment:
    if not isinstance(row, dict):
        raise RegistryError(f"{where}: embodiment entry {row!r} is not a mapping")
    _check_keys(row, Embodiment, f"{where}: embodiment {row.get('name', '?')!r}")
    try:
        return Embodiment(**row)
    except TypeError as exc:
        raise RegistryError(f"{where}: embodiment entry {row!r}: {exc}") from exc


def _dataset(name: str, row: Any, where: str) -> DatasetDef:
    if not isinstance(row, dict):
        raise RegistryError(f"{where}: dataset {name!r} is not a mapping")
    unknown = sorted(set(row) - _DATASET_KEYS)
    if unknown:
        raise RegistryError(f"{where}: dataset {name!r} has unknown key(s) {unknown} (known: {sorted(_DATASET_KEYS)})")
    camera = row.get("camera")
    if camera is not None and not isinstance(camera, dict):
        raise RegistryError(f"{where}: dataset {name!r}: camera must be a mapping, got {camera!r}")
    unknown = sorted(set(camera or {}) - set(_CAMERA_KEYS))
    if unknown:
        raise RegistryError(
            f"{where}: dataset {name!r}: camera has unknown key(s) {unknown} (known: {list(_CAMERA_KEYS)})"
        )
    missing = [k for k in ("id", "adapter", "embodiment") if k not in row]
    if missing:
        raise RegistryError(f"{where}: dataset {name!r} lacks {', '.join(missing)}")
    topics = row.get("topics") or {}
    if not isinstance(topics, dict) or not all(
        isinstance(names, list) and all(isinstance(n, str) for n in names) for names in topics.values()
    ):
        raise RegistryError(f"{where}: dataset {name!r}: topics must map roles to lists of topic names, got {topics!r}")
    if isinstance(row.get("normalization"), dict):
        _check_keys(row["normalization"], NormalizationDef, f"{where}: dataset {name!r}: normalization")
    try:
        topics = {role: tuple(names) for role, names in topics.items()}
        ds = DatasetDef(
            name=name,
            id=int(row["id"]),
            adapter=row["adapter"],
            embodiment=row["embodiment"],
            topics=topics,
            camera=CameraDef(**row["camera"]) if row.get("camera") else None,
            normalization=NormalizationDef(**(row.get("normalization") or {"quantile": 0.95})),
            tf_frames=tuple(row["tf_frames"]) if row.get("tf_frames") else None,
            context_stride=int(row.get("context_stride", 1)),
            heading=str(row.get("heading", "pose")),
            split=row.get("split"),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise RegistryError(f"{where}: dataset {name!r}: malformed entry ({type(exc).__name__}: {exc})") from exc
    if ds.adapter not in ADAPTERS:
        raise RegistryError(f"{where}: dataset {name!r} has unknown adapter {ds.adapter!r} (known: {list(ADAPTERS)})")
    bad_roles = sorted(set(topics) - set(TOPIC_ROLES))
    if bad_roles:
        raise RegistryError(
            f"{where}: dataset {name!r} has unknown topic role(s) {bad_roles} (known: {list(TOPIC_ROLES)})"
        )
    if ds.tf_frames is not None and len(ds.tf_frames) != 2:
        raise RegistryError(f"{where}: dataset {name!r}: tf_frames must be [parent, child], got {list(ds.tf_frames)}")
    if ds.camera is not None and ds.camera.calibration not in CALIBRATION_SOURCES:
        raise RegistryError(
            f"{where}: dataset {name!r}: camera.calibration must be one of {list(CALIBRATION_SOURCES)}, "
            f"got {ds.camera.calibration!r}"
        )
    if ds.camera is not None and ds.camera.calibration == "none" and not ds.camera.assumed_hfov_deg:
        raise RegistryError(f"{where}: dataset {name!r}: camera.calibration 'none' needs camera.assumed_hfov_deg")
    if ds.split is not None and ds.split not in SPLITS:
        raise RegistryError(f"{where}: dataset {name!r}: split {ds.split!r} is not a split ({', '.join(SPLITS)})")
    if ds.heading not in HEADINGS:
        raise RegistryError(f"{where}: dataset {name!r}: heading must be one of {list(HEADINGS)}, got {ds.heading!r}")
    if ds.camera is not None:
        _check_camera_view(ds.camera, f"{where}: dataset {name!r}: camera")
    if ds.context_stride < 1:
        raise RegistryError(f"{where}: dataset {name!r}: context_stride must be >= 1, got {ds.context_stride}")
    return ds


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _check_camera_view(camera: CameraDef, where: str) -> None:
    """The mount and view fields of ``camera`` (``where``: what to name in the error), or RegistryError."""
    mount = camera.mount
    if mount is not None and (
        not isinstance(mount, dict)
        or "z_m" not in mount
        or not set(mount) <= set(MOUNT_KEYS)
        or not all(_number(v) for v in mount.values())
    ):
        raise RegistryError(
            f"{where}.mount must map z_m (the lens height; optionally x_m, y_m, roll_rad, pitch_rad, yaw_rad, "
            f"each 0 when absent) to finite numbers, got {mount!r}"
        )
    for key, (low, high) in (("view_pitch_down_deg", VIEW_PITCH_RANGE_DEG), ("view_hfov_deg", VIEW_HFOV_RANGE_DEG)):
        value = getattr(camera, key)
        if value is not None and not (_number(value) and low < value < high):
            raise RegistryError(f"{where}.{key} must be a number in ({low:g}, {high:g}) degrees, got {value!r}")


def camera_with_view(camera: CameraDef | None, overrides: object, where: str) -> CameraDef:
    """``camera`` (a dataset's) with a spec source's ``camera:`` entry applied: only the
    :data:`CAMERA_VIEW_KEYS` (the mount replaces the dataset's whole mount). RegistryError naming
    ``where`` for anything else, a malformed value, or a dataset without a camera."""
    if not isinstance(overrides, Mapping) or not overrides:
        raise RegistryError(f"{where} must be a mapping of {', '.join(CAMERA_VIEW_KEYS)}, got {overrides!r}")
    unknown = sorted(set(overrides) - set(CAMERA_VIEW_KEYS))
    if unknown:
        raise RegistryError(
            f"{where} has unknown key(s) {unknown}: a source sets only {list(CAMERA_VIEW_KEYS)} "
            "(the lens model is the dataset's)"
        )
    if camera is None:
        raise RegistryError(f"{where}: the dataset has no camera entry to place")
    placed = replace(camera, **dict(overrides))
    _check_camera_view(placed, where)
    return placed


def _merge(base: dict[str, Any], entries: dict[str, Any], kind: str, where: str, user: bool) -> dict[str, Any]:
    """``base`` plus ``entries`` (both name -> entry with ``.id``), checking ids and names.

    Within one layer ids and names are unique. A user entry either overrides a packaged one (same
    name and same id) or is new (a name and an id no earlier entry uses, the id >= USER_ID_MIN)."""
    out = dict(base)
    ids = {e.id: n for n, e in base.items()}
    seen: dict[int, str] = {}
    for name, entry in entries.items():
        if entry.id in seen:
            raise RegistryError(f"{where}: {kind} id {entry.id} is used by both {seen[entry.id]!r} and {name!r}")
        seen[entry.id] = name
        if name in base:
            if entry.id != base[name].id:
                raise RegistryError(
                    f"{where}: {kind} {name!r} has id {entry.id}, but {name!r} already has id "
                    f"{base[name].id} (an override keeps the id; a new {kind} needs a new name)"
                )
        elif entry.id in ids:
            raise RegistryError(
                f"{where}: {kind} {name!r} takes id {entry.id}, which {kind} {ids[entry.id]!r} already has"
            )
        elif user and entry.id < USER_ID_MIN:
            raise RegistryError(
                f"{where}: new {kind} {name!r} has id {entry.id}; user ids start at {USER_ID_MIN} "
                f"(lower ids are the package's)"
            )
        out[name] = entry
    return out


def _layer(data: dict[str, Any], where: str) -> tuple[dict[str, Embodiment], dict[str, Any]]:
    embodiments = data.get("embodiments") or []
    datasets = data.get("datasets") or {}
    if not isinstance(embodiments, list):
        raise RegistryError(f"{where}: 'embodiments' must be a list")
    if not isinstance(datasets, dict):
        raise RegistryError(f"{where}: 'datasets' must be a mapping of name -> entry")
    embs: dict[str, Embodiment] = {}
    for row in embodiments:
        emb = _embodiment(row, where)
        if emb.name in embs:
            raise RegistryError(f"{where}: embodiment name {emb.name!r} is used twice")
        embs[emb.name] = emb
    return embs, {str(name): _dataset(str(name), row, where) for name, row in datasets.items()}


def _check_embodiments(datasets: dict[str, DatasetDef], embodiments: dict[str, Embodiment], where: str) -> None:
    for ds in datasets.values():
        if ds.embodiment not in embodiments:
            raise RegistryError(
                f"{where}: dataset {ds.name!r} names unknown embodiment {ds.embodiment!r} "
                f"(known: {', '.join(sorted(embodiments))})"
            )


def registry_from_document(data: dict[str, Any], where: str, base: Registry | None = None) -> Registry:
    """``base`` (None: nothing) extended and overridden by one document in the registry files'
    schema (``embodiments:`` list, ``datasets:`` mapping); a base means its entries are the
    package's and the document's are the user's (ids from USER_ID_MIN for new ones)."""
    embs, dss = _layer(data, where)
    user = base is not None
    base = base or Registry({}, {})
    embodiments = _merge(base.embodiments, embs, "embodiment", where, user)
    datasets = _merge(base.datasets, dss, "dataset", where, user)
    _check_embodiments(datasets, embodiments, where)
    return Registry(datasets, embodiments)


def packaged_registry() -> Registry:
    """The registry shipped in ``schemas/embodiments.yaml`` and ``schemas/datasets.yaml``."""
    embs = registry_from_document(_read_yaml(None, "embodiments.yaml"), "schemas/embodiments.yaml")
    data = {
        "embodiments": [asdict(e) for e in embs.embodiments.values()],
        "datasets": _read_yaml(None, "datasets.yaml").get("datasets") or {},
    }
    return registry_from_document(data, "schemas/datasets.yaml")


def recorded_registry(manifest: Mapping[str, Any] | None, where: str = "manifest.json") -> Registry:
    """The registry a build's manifest records (its ``registry``), else the packaged one (no
    manifest, or one from before manifests recorded it)."""
    recorded = (manifest or {}).get("registry")
    return registry_from_document(recorded, where) if recorded else packaged_registry()


def build_registry(
    files: Sequence[Path] = (), inline: dict[str, Any] | None = None, where: str = "build spec"
) -> Registry:
    """The packaged registry, then each user registry file in order, then ``inline`` (a spec's
    ``embodiments:`` / ``datasets:`` sections), each layer validated as the packaged files are."""
    registry = packaged_registry()
    for path in files:
        registry = registry_from_document(_read_yaml(Path(path), ""), str(path), base=registry)
    if inline and (inline.get("embodiments") or inline.get("datasets")):
        registry = registry_from_document(inline, where, base=registry)
    return registry


def load_embodiments(path: Path | None = None) -> dict[str, Embodiment]:
    """Embodiments by name, from ``path`` or the packaged ``schemas/embodiments.yaml``."""
    if path is None:
        return packaged_registry().embodiments
    return registry_from_document(_read_yaml(path, ""), str(path)).embodiments


def load_datasets(path: Path | None = None, embodiments: dict[str, Embodiment] | None = None) -> dict[str, DatasetDef]:
    """Dataset definitions by name, checked against the embodiment registry."""
    if path is None and embodiments is None:
        return packaged_registry().datasets
    embodiments = load_embodiments() if embodiments is None else embodiments
    data = {
        "embodiments": [asdict(e) for e in embodiments.values()],
        "datasets": (_read_yaml(path, "datasets.yaml").get("datasets") or {}),
    }
    return registry_from_document(data, str(path or "schemas/datasets.yaml")).datasets
