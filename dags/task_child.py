"""What a worker's task process runs (:mod:`fleetdata.dags.task_process`), in a module that imports
no dask, so the task processes never load it."""

from __future__ import annotations

import importlib
import os
import threading
import time
from typing import Any

import cloudpickle

from fleetdata.dags.tasks import TaskResult, execute_batch

# How often a task process checks that its worker is alive: a worker killed outright (SIGKILL, the
# kernel's OOM killer) cannot stop its pool, and a pool's processes never see it go (each holds the
# writing end of their shared call queue, so none reads an end of file).
PARENT_POLL_S = 1.0
PARENT_DIED = 70  # a task process's exit status when its worker died first


def exit_with_parent(parent_pid: int) -> None:
    """A task process's initializer: ends this process, a task running in it included, within
    :data:`PARENT_POLL_S` of the death of ``parent_pid``, its worker, so that none runs on, or
    writes into a build, after its worker is gone."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(PARENT_DIED)

    threading.Thread(target=watch, name="fleetdata-watch-worker", daemon=True).start()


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
