"""What a worker's task process runs (:mod:`fleetdata.dags.task_process`), in a module that imports
no dask, so the task processes never load it."""

from __future__ import annotations

import importlib
from typing import Any

import cloudpickle


def import_stages() -> None:
    """Imports what every task needs: the stages and their libraries (a new process's first call)."""
    importlib.import_module("fleetdata.dags.stages")


def run_call(call: bytes) -> Any:
    """``fn(*args)`` of ``call``, a cloudpickled ``(fn, args)``."""
    fn, args = cloudpickle.loads(call)
    return fn(*args)
