"""Readers of non-ROS release layouts, one module per layout, behind the one LogReader contract.

Each module ``pipeline/logs/releases/<adapter>.py`` (the adapter names are
``schemas.registry.RELEASE_ADAPTERS``) defines:

- ``READER``: a :class:`~fleetdata.pipeline.logs.reader.LogReader` subclass constructed as
  ``READER(path, source, dataset)``: ``path`` is what the build spec's glob matched (the log's
  identity: a file or a folder of the release), ``source`` names it in problem texts and
  ``dataset`` is its :class:`~fleetdata.schemas.registry.DatasetDef`. It reads the layout exactly
  as the release's own devkit does (file names, columns, units, quaternion order, frames, stamps)
  and yields the log layer's records (:mod:`fleetdata.pipeline.logs.messages`): frames as
  ``ImageMsg`` (JPEG stills, or H.264 access units in Annex B with ``kind='video'``, see
  :mod:`fleetdata.pipeline.logs.video_file`), poses as ``PoseMsg`` in the log's own odom frame
  (REP-103), fixes as ``GpsMsg``. Its ``topics`` are fixed names (what the dataset's ``topics:``
  lists). Where the release carries the camera, ``release_calibration()`` returns it as a
  document of the fleetdata calibration JSON schema (``camera.calibration: release``).
  Failures are the log layer's: ``LogError`` (a quarantine reason naming the file) when the log
  cannot be used at all, ``LogBroken`` after what was read when it breaks off part-way, ``BadMsg``
  for one frame or row that does not convert.
- ``companions(path) -> tuple[PurePath, ...]``: the other files the reader opens for the log at
  ``path`` (a video beside a table, a calibration file, ...), named from ``path`` alone. The build
  hashes them with the log (a changed video re-runs the log's tasks) and fetches them with it from
  an object store, keeping their places relative to the source root. A companion that does not
  exist is hashed as missing and reported by the reader.

:func:`release_reader` and :func:`release_companions` look a module up by adapter name; modules
are imported on first use, so a build imports only the readers its datasets use.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path, PurePath
from types import ModuleType

from fleetdata.pipeline.logs.reader import LogReader
from fleetdata.schemas.registry import RELEASE_ADAPTERS, DatasetDef


def _module(adapter: str) -> ModuleType:
    if adapter not in RELEASE_ADAPTERS:
        raise KeyError(f"no release reader for adapter {adapter!r} (release adapters: {list(RELEASE_ADAPTERS)})")
    return importlib.import_module(f"{__name__}.{adapter}")


def release_reader(adapter: str) -> Callable[[Path, str, DatasetDef], LogReader]:
    """The reader class of a release adapter (called as ``READER(path, source, dataset)``)."""
    return _module(adapter).READER


def release_companions(adapter: str, path: PurePath) -> tuple[PurePath, ...]:
    """The files besides ``path`` that the adapter's reader opens for that log ((): not a release
    adapter)."""
    return tuple(_module(adapter).companions(path)) if adapter in RELEASE_ADAPTERS else ()
