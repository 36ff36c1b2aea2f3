"""fleetdata: the training-data factory for a sidewalk-navigation policy.

The import root of every package of the project (``fleetdata.schemas``, ``fleetdata.pipeline``,
``fleetdata.anchors``, ``fleetdata.loaders``, ``fleetdata.dags``, ``fleetdata.bench``), installed
from the repository's top-level folders, plus the command line (:mod:`fleetdata.cli`).
"""

from importlib.metadata import PackageNotFoundError, version


def package_version() -> str:
    """The installed package's version (its metadata, as pip reports it); ``unknown`` when run from
    a source tree that was never installed."""
    try:
        return version("fleetdata")
    except PackageNotFoundError:
        return "unknown"
