"""What a worker's task process runs (:mod:`fleetdata.dags.task_process`), in a module that imports
no dask, so the task processes never load it."""

from __future__ import annotations

import importlib
from typing import Any

import cloudpickle

from fleetdata.dags.tasks import TaskResult, execute_batch


def import_stages() -> None:
    """Imports what every task needs: the stages and their libraries (a new process's first call)."""
    importlib.import_module("fleetdata.dags.stages")


def run_call(call: bytes) -> Any:
    """``fn(*args)`` of ``call``, a cloudpickled ``(fn, args)``."""
    fn, args = cloudpickle.loads(call)
    return fn(*args)


def execute_pickled(tasks: list[bytes], root: str, inputs: list[list[TaskResult]], rehash: bool) -> list[TaskResult]:
    """:func:`fleetdata.dags.tasks.execute_batch` of ``tasks``, each a cloudpickled :class:`Task`."""
    return execute_batch([cloudpickle.loads(t) for t in tasks], root, inputs, rehash)
