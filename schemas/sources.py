"""The source contract: one log of a build as the spec resolves it (:func:`fleetdata.dags.spec.resolve_sources`)
and every stage reads it.

``path``: the log (a local path or an fsspec URL on the build's client; a task gets a local copy);
``source``: its identity, the glob's match relative to the source root (stable when the root
moves); ``dataset`` and ``robot_instance``: registry names; ``calibration``, ``companions``, ``split``
and ``camera``: what the spec gives it (each field's comment says how it is used).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fleetdata.schemas.registry import CameraDef


@dataclass(frozen=True)
class SourceRef:
    """One source log of a build: where it is, its identity, dataset and robot, and what the spec
    fixes for it."""

    # Local paths, or fsspec URLs on a build's client: a task gets a local copy (dags.tasks).
    path: Path | str
    source: str
    dataset: str
    robot_instance: str
    calibration: Path | str | None = None
    # Further files the log's reader opens (a release layout's video beside its table, ...):
    # hashed and fetched with the log (pipeline.logs.releases).
    companions: tuple[Path | str, ...] = ()
    # Every episode's split when the spec fixes it (a source's split or split list, a dataset's
    # split: dags.spec); None: the seeded hash of params.split (split_of). In the source's fingerprint.
    split: str | None = None
    # The camera placed by the spec's source entry (its dataset's camera with the source's mount and
    # view: dags.spec); None: the dataset's own. Read by the video stage; in the source's fingerprint.
    camera: CameraDef | None = None
