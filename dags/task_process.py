"""The processes a dask worker runs the build's tasks in: children it spawns, with no dask in them.

:class:`TaskProcesses` is the worker plugin a build registers (on its own LocalCluster or on a
``--scheduler``'s workers, and on any worker that joins later). On each worker it starts a pool of
as many spawned processes as the worker has threads, at once (their imports overlap the build's
fingerprinting); they inherit the worker's environment and live as long as the worker, from build
to build, and end within a second of its death where it cannot stop them (killed outright:
:func:`fleetdata.dags.task_child.exit_with_parent`). :func:`in_task_process` (called in a
worker's thread) runs a function there: function and arguments are pickled there with
cloudpickle, as dask ships tasks, and the result back: tens of KB for a batch of tasks.
:func:`execute_batch_in_process` runs a batch of tasks so, pickled by the client
(the worker itself then never imports the stages); where a process dies
while it runs one (a decoder's crash, the kernel's OOM killer), each task of the batch is retried
alone in a new process, and a task whose process dies again fails with :data:`PROCESS_DIED`: the
others, and the worker, carry on. A batch of an ``on_worker`` stage's tasks (the anchors, which
send per-block tasks of their own to the cluster) runs in the worker's thread.

A worker that may not start processes (daemonic: ``dask worker``'s default) or one without the
plugin runs them in its own thread, as does a plugin made with ``processes=False`` (workers that
are threads of the build's process, to debug); :func:`task_process_kind`, run on a worker, says which.

Why: the same task functions run slower in a worker's thread than in a process of their own, even
pure Python: the worker's event loop, profiler and heartbeat threads take the GIL many times a
second, and its heap holds dask's objects. ``bench stages`` measures the difference.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import cloudpickle
from distributed import Worker, WorkerPlugin, get_worker

from fleetdata.dags.task_child import execute_pickled, exit_with_parent, import_stages, run_call
from fleetdata.dags.tasks import Task, TaskResult, failure

PROCESSES, THREADS = "processes", "threads"
# The error of a task whose process died twice running it, the second time alone.
PROCESS_DIED = "its process died while running it (a crash in native code, or killed: out of memory?)"


class _RespawningPool:
    """``n`` spawned processes; after one died (the pool is broken), the next submit starts new ones."""

    def __init__(self, n: int):
        self._n = n
        self._lock = threading.Lock()  # the worker's threads submit side by side
        self._pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(
            self._n,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=exit_with_parent,
            initargs=(os.getpid(),),
        )
        for _ in range(self._n):
            pool.submit(import_stages)
        return pool

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        with self._lock:
            try:
                return self._pool.submit(fn, *args, **kwargs)
            except BrokenProcessPool:
                self._pool.shutdown(wait=False)
                self._pool = self._start()
                return self._pool.submit(fn, *args, **kwargs)

    def stop(self, grace_s: float = 1.0) -> None:
        """Shuts the pool down; a task still running after ``grace_s`` is killed, so that none
        writes after its worker closed (well within the 5 s after which dask's nanny kills a
        closing worker, and its task processes would live on)."""
        # ProcessPoolExecutor gains terminate_workers() only in Python 3.14. Killing idle
        # processes instead of shutting down leaks its queues' semaphores (a warning at exit).
        processes = list(self._pool._processes.values())  # type: ignore[attr-defined]
        closing = threading.Thread(target=self._pool.shutdown, kwargs={"wait": True, "cancel_futures": True})
        closing.start()
        closing.join(grace_s)
        if closing.is_alive():
            for process in processes:
                process.terminate()
            closing.join()


class TaskProcesses(WorkerPlugin):
    """Gives each worker its task processes (see the module docstring)."""

    name = "fleetdata-task-processes"
    idempotent = True  # a later build on the same cluster keeps the warm processes

    def __init__(self, processes: bool = True):
        self.processes = processes
        self.pool: _RespawningPool | None = None  # set on the worker

    def setup(self, worker: Worker) -> None:
        if self.processes and not multiprocessing.current_process().daemon:
            self.pool = _RespawningPool(worker.state.nthreads)

    def teardown(self, worker: Worker) -> None:
        # A closing worker (the build ended, or was interrupted) stops a task still running: the
        # build's lock is released after it, and its task processes must not outlive it.
        if self.pool is not None:
            self.pool.stop()


def _pool(worker: Worker) -> _RespawningPool | None:
    plugin = worker.plugins.get(TaskProcesses.name)
    return plugin.pool if isinstance(plugin, TaskProcesses) else None


def task_process_kind(dask_worker: Worker) -> str:
    """Where ``dask_worker`` runs a build's tasks: :data:`PROCESSES` or :data:`THREADS`; run with
    ``Client.run``."""
    return THREADS if _pool(dask_worker) is None else PROCESSES


def in_task_process(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a task process of the worker this runs on (in this thread where it has
    none, or outside a worker); raises ``BrokenProcessPool`` when that process dies."""
    try:
        pool = _pool(get_worker())
    except ValueError:  # not on a worker
        pool = None
    if pool is None:
        return fn(*args)
    return pool.submit(run_call, cloudpickle.dumps((fn, args))).result()


def execute_batch_in_process(
    tasks: list[bytes], root: str, inputs: list[list[TaskResult]], rehash: bool = False, on_worker: bool = False
) -> list[TaskResult]:
    """:func:`fleetdata.dags.tasks.execute_batch` of ``tasks``, each a cloudpickled :class:`Task`
    (:func:`pickled_tasks`), in a task process; ``on_worker``: in this thread. The worker passes
    the tasks on unread, so only its task processes import the stages' libraries (4 s of CPU
    each here). Where a process dies, each task is run again alone (those done meanwhile find
    their markers), and one whose process dies again fails with :data:`PROCESS_DIED`."""
    if on_worker:
        return execute_pickled(tasks, root, inputs, rehash)
    try:
        return in_task_process(execute_pickled, tasks, root, inputs, rehash)
    except BrokenProcessPool:
        pass
    out: list[TaskResult] = []
    for task in tasks:
        try:
            (result,) = in_task_process(execute_pickled, [task], root, [*inputs, out], rehash)
        except BrokenProcessPool:
            result = failure(cloudpickle.loads(task), PROCESS_DIED)
        out.append(result)
    return out


def pickled_tasks(tasks: list[Task]) -> list[bytes]:
    """``tasks`` as :func:`execute_batch_in_process` takes them."""
    return [cloudpickle.dumps(t) for t in tasks]


def thread_workers_warning(kinds: dict[str, str]) -> str | None:
    """The warning for the workers (by address) that run tasks in their threads; None when none do."""
    threads = sorted(addr for addr, kind in kinds.items() if kind == THREADS)
    if not threads:
        return None
    return (
        f"{len(threads)} of {len(kinds)} dask worker(s) are daemonic processes (e.g. {threads[0]}), which cannot "
        f"start the processes the build runs its tasks in: they run in the workers' threads, slower; start the "
        f"workers with `distributed.worker.daemon: false` in their dask config (see the README's cluster recipe)"
    )
