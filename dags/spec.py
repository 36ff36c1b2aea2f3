"""Build specs: which sources go into a build, and with which parameters.

A spec is YAML::

    name: demo
    sources:
      - dataset: fleet                 # a name from schemas/datasets.yaml
        root: data/sample              # relative paths resolve against the working directory
                                       # at load time (workers get absolute paths); or an
                                       # fsspec URL (s3://bucket/logs): workers fetch each log
        glob: "fleet/*/*"              # logs under root; the match relative to root is the
                                       # source identity (stable when the root moves)
        robot_instance: "{parent}"     # literal, or {parent} (log's parent folder) / {stem}
        calibration: "calibration/{robot_instance}.json"   # relative to root
        split: train                   # optional: every episode of these logs in this split, or
        # split_list: splits/x.yaml    # a file of split -> [log identities] (relative to the spec)
        camera:                        # optional: where these logs' camera sits and the view, for
          mount: {z_m: 0.45, pitch_rad: 0.1}   # any calibration format (camera_info and Kalibr
          view_pitch_down_deg: 5       # carry no mount); also view_hfov_deg. A calibration
                                       # file's own mount still wins (fleetdata JSON, releases)
    params:
      split: {seed: 0, val: 0.1, test: 0.1, eval: 0.1}   # shares of episodes; train takes the rest
      timeline: {max_missing_ticks: 2}
    registry: [robots/husky.yaml]      # optional: user registry files (relative to the spec)
    embodiments: [...]                 # optional: new or overriding entries, exactly the schema
    datasets: {...}                    # of schemas/embodiments.yaml and schemas/datasets.yaml

``load_spec`` validates it (the registry layers included, see :mod:`fleetdata.schemas.registry`) and
``resolve_sources`` expands the globs in sorted order. An unknown key anywhere is a :class:`SpecError`
naming the file and the key.

Splits: an episode's split is its source's ``split``, else the split its log's identity has in the
source's ``split_list`` (a YAML or JSON mapping of split name -> list of identities, as the glob
matches them relative to the root), else its dataset entry's ``split``, else the seeded hash of
``params.split`` (:func:`fleetdata.pipeline.ingest.stage.split_of`). A log the glob matches that
its split list does not name is a spec error (list it or narrow the glob); identities of the list
that match no log are ignored (a list may cover a whole release of which only part is here).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path, PurePath, PurePosixPath

import fsspec

from fleetdata.dags.params import ParamError, check_params
from fleetdata.pipeline.logs.releases import release_companions
from fleetdata.schemas.bounded_yaml import YamlError, read_yaml
from fleetdata.schemas.problems import printable
from fleetdata.schemas.registry import CameraDef, DatasetDef, Registry, RegistryError, build_registry, camera_with_view
from fleetdata.schemas.sources import SourceRef
from fleetdata.schemas.tables import SPLITS
from fleetdata.storage.store import is_remote, local_path, storage_failure

SPEC_KEYS = ("name", "sources", "params", "registry", "embodiments", "datasets")
SOURCE_KEYS = ("dataset", "root", "glob", "robot_instance", "calibration", "split", "split_list", "camera")


class SpecError(ValueError):
    """A build spec is malformed."""


@dataclass(frozen=True)
class SourceSpec:
    dataset: str
    root: Path | str  # a local folder, or an fsspec URL (storage.store.is_remote)
    glob: str
    robot_instance: str
    calibration: str | None = None
    split: str | None = None  # every episode of these logs in this split
    split_list: dict[str, str] | None = None  # log identity -> split (an official split list)
    split_list_path: Path | None = None  # the file it came from, for errors
    camera: CameraDef | None = None  # the dataset's camera placed by the entry's camera: (mount, view)


@dataclass(frozen=True)
class BuildSpec:
    name: str
    sources: tuple[SourceSpec, ...]
    params: dict = field(default_factory=dict)
    path: Path | None = None
    registry: Registry | None = None  # the packaged registry plus the spec's user entries


def _spec_registry(path: Path, data: dict) -> Registry:
    files = data.get("registry") or []
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise SpecError(f"{path}: 'registry' must be a list of registry file paths")
    inline = {k: data[k] for k in ("embodiments", "datasets") if data.get(k)}
    try:
        return build_registry([Path(path).parent / f for f in files], inline, where=f"{path}")
    except RegistryError as exc:
        raise SpecError(str(exc)) from exc


def load_spec(path: Path, root: str | Path | None = None) -> BuildSpec:
    """The spec at ``path``, validated; ``root`` (a folder or URL) replaces every source's
    ``root`` (the same spec over another copy of its data: ``fleetdata build --root``)."""
    try:
        data = read_yaml(Path(path), "build spec")  # bounded: no alias bombs, no binary files
    except YamlError as exc:
        raise SpecError(str(exc)) from None
    if not isinstance(data, dict) or not isinstance(data.get("sources"), list) or not data["sources"]:
        raise SpecError(f"{path}: a build spec needs a non-empty 'sources' list")
    _known_keys(path, "the spec", data, SPEC_KEYS)
    try:
        params = check_params(data.get("params"))
    except ParamError as exc:
        raise SpecError(f"{path}: {exc}") from None
    registry = _spec_registry(Path(path), data)
    datasets = registry.datasets
    sources = []
    for i, src in enumerate(data["sources"]):
        if not isinstance(src, dict):
            raise SpecError(f"{path}: sources[{i}] is not a mapping")
        _known_keys(path, f"sources[{i}]", src, SOURCE_KEYS)
        missing = [k for k in ("dataset", "root", "glob") if k not in src]
        if missing:
            raise SpecError(f"{path}: sources[{i}] lacks {', '.join(missing)}")
        for key in ("dataset", "root", "glob", "robot_instance", "calibration"):
            if src.get(key) is not None and not isinstance(src[key], str):
                raise SpecError(f"{path}: sources[{i}] {key} must be a string, got {src[key]!r}")
        for key, names in (("robot_instance", _TEMPLATE_NAMES[:-1]), ("calibration", _TEMPLATE_NAMES)):
            _check_template(path, f"sources[{i}] {key}", src.get(key) or "", names)
        if Path(str(src["glob"])).is_absolute():
            raise SpecError(f"{path}: sources[{i}] glob {src['glob']!r} is absolute; globs are relative to 'root'")
        if ".." in PurePosixPath(str(src["glob"])).parts:
            raise SpecError(f"{path}: sources[{i}] glob {src['glob']!r} leaves its root ('..'); set 'root' instead")
        if src["dataset"] not in datasets:
            raise SpecError(
                f"{path}: sources[{i}] names unknown dataset {src['dataset']!r} (known: {', '.join(sorted(datasets))})"
            )
        where = src["root"] if root is None else root
        # Resolved here, on the client: remote workers have another working directory.
        sources.append(
            SourceSpec(
                src["dataset"],
                str(where).rstrip("/") if is_remote(where) else _resolved_root(path, i, where),
                src["glob"],
                str(src.get("robot_instance", f"{src['dataset']}-unknown")),
                src.get("calibration"),
                *_source_split(path, i, src),
                camera=_source_camera(path, i, src, datasets[src["dataset"]]),
            )
        )
    if not isinstance(data.get("name", ""), str):
        raise SpecError(f"{path}: name must be a string, got {data['name']!r}")
    return BuildSpec(str(data.get("name", Path(path).stem)), tuple(sources), params, Path(path), registry)


def _source_camera(path: Path, i: int, src: dict, dataset: DatasetDef) -> CameraDef | None:
    """A source entry's ``camera:`` (mount, view_pitch_down_deg, view_hfov_deg) applied to its
    dataset's camera, checked; None without one."""
    if "camera" not in src:
        return None
    try:
        return camera_with_view(dataset.camera, src["camera"], f"sources[{i}].camera")
    except RegistryError as exc:
        raise SpecError(f"{path}: {exc}") from None


def _known_keys(path: Path, what: str, entry: dict, known: tuple[str, ...]) -> None:
    unknown = sorted(str(k) for k in entry if k not in known)
    if unknown:
        raise SpecError(f"{path}: {what} has unknown key(s) {', '.join(unknown)} (known: {', '.join(known)})")


def _split_name(path: Path, where: str, split: object) -> str:
    if split not in SPLITS:
        raise SpecError(f"{path}: {where} {split!r} is not a split ({', '.join(SPLITS)})")
    return split


def _source_split(path: Path, i: int, src: dict) -> tuple[str | None, dict[str, str] | None, Path | None]:
    """A source entry's ``split`` or ``split_list`` (read, relative to the spec), checked."""
    if "split" in src and "split_list" in src:
        raise SpecError(f"{path}: sources[{i}] gives both split and split_list; give one")
    if "split" in src:
        return _split_name(path, f"sources[{i}] split", src["split"]), None, None
    if "split_list" not in src:
        return None, None, None
    if not isinstance(src["split_list"], str):
        raise SpecError(f"{path}: sources[{i}] split_list must be a file path, got {src['split_list']!r}")
    list_path = Path(path).parent / src["split_list"]
    return None, read_split_list(list_path), list_path


def read_split_list(path: Path) -> dict[str, str]:
    """An official split list (a YAML or JSON mapping of split name -> list of log identities) as
    identity -> split; SpecError naming the file for anything else, or an identity in two splits."""
    try:
        data = read_yaml(path, "split list")
    except YamlError as exc:
        raise SpecError(str(exc)) from None
    if not isinstance(data, dict):
        raise SpecError(f"{path}: a split list maps split names ({', '.join(SPLITS)}) to lists of log identities")
    out: dict[str, str] = {}
    for split, identities in data.items():
        _split_name(path, "key", split)
        if not isinstance(identities, list) or not all(isinstance(x, str) for x in identities):
            raise SpecError(f"{path}: {split} must be a list of log identities (paths relative to the root)")
        for identity in identities:
            if out.setdefault(identity, split) != split:
                raise SpecError(f"{path}: {identity!r} is in both {out[identity]} and {split}")
    return out


def _resolved_root(path: Path, i: int, root: str | Path) -> Path:
    """A local root as an absolute path; a symlink loop is a spec error (resolve raises)."""
    try:
        return Path(root).resolve()
    except (RuntimeError, OSError) as exc:  # RuntimeError: 'Symlink loop from ...' (Python < 3.13)
        raise SpecError(f"{path}: sources[{i}] root {str(root)!r} cannot be resolved: {exc}") from None


# The names a source's robot_instance and calibration templates may use (robot_instance: not itself).
_TEMPLATE_NAMES = ("parent", "stem", "name", "robot_instance")


def _template(text: str, log: PurePath, robot_instance: str = "") -> str:
    return text.format(parent=log.parent.name, stem=log.stem, name=log.name, robot_instance=robot_instance)


def _check_template(path: Path, where: str, text: str, names: tuple[str, ...]) -> None:
    """A name template that formats with ``names`` only, else SpecError (a typo like ``{robot}``)."""
    try:
        text.format(**dict.fromkeys(names, ""))
    except (KeyError, IndexError, ValueError) as exc:
        what = f"unknown name {{{exc.args[0]}}}" if isinstance(exc, KeyError) else f"not a template: {exc}"
        raise SpecError(f"{path}: {where} {text!r}: {what} (names: {', '.join(names)})") from None


def resolve_sources(spec: BuildSpec) -> list[SourceRef]:
    """Every log the spec names, in a deterministic order (spec order, then sorted path); a
    source under a URL root has URL strings as its path and calibration. Its identity is the
    match relative to the root, as valid UTF-8: a file name that is not (bytes from another
    locale) keeps its bytes, backslash-escaped, so it still names the file and stays unique."""
    refs = []
    for i, src in enumerate(spec.sources):
        unlisted: list[str] = []
        if isinstance(src.root, Path) and not src.root.is_dir():
            what = "is not a folder" if src.root.exists() else "does not exist"
            raise SpecError(f"{spec.path}: sources[{i}] root {src.root} {what}")
        try:
            matches = _matches(src)
            if not matches and isinstance(src.root, str) and not fsspec.core.url_to_fs(src.root)[0].exists(src.root):
                raise FileNotFoundError(src.root)
        except Exception as exc:
            if not isinstance(exc, FileNotFoundError) and storage_failure(exc) is None:
                raise
            raise SpecError(
                f"{spec.path}: sources[{i}] root {src.root} does not exist (nor, maybe, its bucket)"
            ) from None
        for log, path, rel in matches:
            if path.name.startswith("."):
                continue  # temporary files of an unfinished write
            robot = _template(src.robot_instance, path)
            cal = _below(src.root, _template(src.calibration, path, robot)) if src.calibration else None
            adapter = spec.registry.datasets[src.dataset].adapter if spec.registry else ""
            # Under the root as the log's own location spells it (a store may normalise the root).
            base = src.root if isinstance(log, Path) else str(log)[: len(str(log)) - len(rel)].rstrip("/")
            companions = tuple(_below(base, c.as_posix()) for c in release_companions(adapter, PurePosixPath(rel)))
            identity = printable(rel)
            split = src.split
            if src.split_list is not None:
                split = src.split_list.get(identity)
                if split is None:
                    unlisted.append(identity)
            elif split is None and spec.registry:
                split = spec.registry.datasets[src.dataset].split
            refs.append(SourceRef(log, identity, src.dataset, robot, cal, companions, split, src.camera))
        if unlisted:
            raise SpecError(
                f"{spec.path}: sources[{i}]: {len(unlisted)} log(s) the glob matches are not in the split list "
                f"{src.split_list_path} (e.g. {unlisted[0]!r}); list them or narrow the glob"
            )
    return refs


def check_output(spec: BuildSpec, out: str | Path) -> None:
    """Refuse a build location inside a local source root, or holding one: the build would become
    a source of itself (or its pruning would delete sources)."""
    target = str(out).rstrip("/") if is_remote(out) else local_path(out).resolve()
    for i, src in enumerate(spec.sources):
        root = src.root
        if isinstance(root, str) and isinstance(target, str):
            a, b = f"{root}/", f"{target}/"
            inside, holds = b.startswith(a), a.startswith(b)
        elif isinstance(root, Path) and isinstance(target, Path):
            inside, holds = root == target or root in target.parents, target in root.parents
        else:  # a local folder and a URL never overlap
            continue
        if inside or holds:
            where = "is inside" if inside else "holds"
            raise SpecError(
                f"{spec.path}: the build {out} {where} sources[{i}]'s root {src.root}; put the build elsewhere"
            )


def _matches(src: SourceSpec) -> list[tuple[Path | str, PurePath, str]]:
    """(log location, its path for the name templates, its posix path relative to the root) of
    every match of ``src.glob``, sorted: a Path under a local root, a URL under a URL root."""
    if not isinstance(src.root, str):
        return [(log, log, log.relative_to(src.root).as_posix()) for log in sorted(src.root.glob(src.glob))]
    fs, root = fsspec.core.url_to_fs(src.root)
    root, protocol = root.rstrip("/"), src.root.split("://", 1)[0]
    return [(f"{protocol}://{m}", PurePosixPath(m), m[len(root) + 1 :]) for m in sorted(fs.glob(f"{root}/{src.glob}"))]


def _below(root: Path | str, rel: str) -> Path | str:
    return root / rel if isinstance(root, Path) else f"{root}/{rel}"
