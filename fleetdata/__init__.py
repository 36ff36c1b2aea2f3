"""fleetdata: the training-data factory for a sidewalk-navigation policy.

The import root of every package of the project (``fleetdata.schemas``, ``fleetdata.pipeline``,
``fleetdata.anchors``, ``fleetdata.loaders``, ``fleetdata.dags``, ``fleetdata.bench``), installed
from the repository's top-level folders, plus the command line (:mod:`fleetdata.cli`).
"""
