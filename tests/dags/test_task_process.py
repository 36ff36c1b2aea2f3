"""Where a build's tasks run: in processes each worker spawns (no dask in them), which inherit the
worker's environment and survive from build to build; a task whose process dies fails alone and
the next gets a new process; in the workers' threads where a worker may not start processes
(daemonic, as `dask worker` starts them by default: the build warns) or is a thread of the
build's own process."""

from __future__ import annotations

import logging
import os
import signal
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import psutil
import pytest
from distributed import Client, LocalCluster

from fleetdata.dags.runner import _client
from fleetdata.dags.task_process import (
    PROCESS_DIED,
    PROCESSES,
    THREADS,
    execute_batch_in_process,
    in_task_process,
    pickled_tasks,
    task_process_kind,
    thread_workers_warning,
)
from fleetdata.dags.tasks import Task, TaskOutput


def _where() -> tuple[int, int, str | None]:
    return os.getpid(), os.getppid(), os.environ.get("MALLOC_TRIM_THRESHOLD_")


def _run(client: Client, fn, *args):
    return client.submit(in_task_process, fn, *args, pure=False).result()


def _worker_pid(client: Client) -> int:
    (pid,) = client.run(os.getpid).values()
    return pid


def test_the_builds_workers_run_tasks_in_processes_of_their_own_kept_from_build_to_build(monkeypatch):
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    client, cluster = _client(None, 1, True)
    try:
        assert set(client.run(task_process_kind).values()) == {PROCESSES}
        pid, parent, threshold = _run(client, _where)
        assert parent == _worker_pid(client) and pid != os.getpid()
        assert threshold is None  # the worker's environment: glibc's own malloc settings
        # A second build on the same cluster (`--scheduler`) registers the plugin again: same processes.
        second, none = _client(cluster.scheduler_address, None, True)
        try:
            assert none is None
            assert _run(second, _where)[0] == pid
        finally:
            second.close()
    finally:
        client.close()
        cluster.close()


def _kill_if(root: Path, *args, upstream, die: bool) -> TaskOutput:
    if die:
        os.kill(os.getpid(), signal.SIGKILL)
    (root / f"{os.getpid()}.txt").write_text("ran")
    return TaskOutput([], {"pid": os.getpid()})


def test_a_task_whose_process_dies_fails_alone_and_the_next_gets_a_new_process(tmp_path: Path):
    tasks = [Task("t", "1", f"task {i}", _kill_if, params={"die": i == 1}) for i in range(3)]
    client, cluster = _client(None, 1, True)
    try:
        worker = _worker_pid(client)
        first = _run(client, _where)[0]
        with pytest.raises(BrokenProcessPool):
            _run(client, os.kill, first, signal.SIGKILL)
        results = client.submit(execute_batch_in_process, pickled_tasks(tasks), str(tmp_path), [], pure=False).result()
        assert [r.ok for r in results] == [True, False, True]
        assert results[1].error == PROCESS_DIED and results[1].label == "task 1"
        assert first not in {r.payload.get("pid") for r in results}
        assert _run(client, _where)[1] == worker  # the same worker: it was not restarted
    finally:
        client.close()
        cluster.close()


def test_a_closing_worker_stops_its_task_processes_with_a_task_still_running():
    # An interrupted build closes its cluster and then releases its lock: nothing of it may write on.
    client, cluster = _client(None, 1, True)
    try:
        pid = _run(client, _where)[0]
        client.submit(in_task_process, time.sleep, 120, pure=False)
        time.sleep(2)  # the sleep is running in that process
        assert psutil.pid_exists(pid)
    finally:
        client.close()
        start = time.monotonic()
        cluster.close()
    assert time.monotonic() - start < 60  # not after the task's 120 s
    assert not psutil.pid_exists(pid)


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_a_killed_workers_task_processes_end_with_it_a_task_still_running():
    # SIGKILL (the kernel's OOM killer, a scheduler's hard kill) leaves the worker no teardown: its
    # pool's processes would wait for work for good, and one running a task would go on writing.
    client, cluster = _client(None, 1, True)
    try:
        worker = _worker_pid(client)
        pid = _run(client, _where)[0]
        client.submit(in_task_process, time.sleep, 120, pure=False)
        time.sleep(2)  # the sleep is running in that process
        os.kill(worker, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while not _gone(pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _gone(pid), "the killed worker's task process lives on"
    finally:
        client.close()
        cluster.close()


def test_daemonic_workers_run_tasks_in_their_threads_and_a_build_on_them_warns(caplog):
    # dask's defaults, as `dask worker` starts them: daemonic processes may not start processes
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with caplog.at_level(logging.WARNING, logger="fleetdata.dags.runner"):
            client, _ = _client(cluster.scheduler_address, None, True)
        try:
            assert set(client.run(task_process_kind).values()) == {THREADS}
            assert _run(client, os.getpid) == _worker_pid(client)
        finally:
            client.close()
    (line,) = [r.getMessage() for r in caplog.records if "daemonic" in r.getMessage()]
    assert line.startswith("1 of 1 dask worker(s) are daemonic processes (e.g. tcp://")
    assert "`distributed.worker.daemon: false`" in line


def test_a_threaded_local_cluster_runs_tasks_in_this_process():
    client, cluster = _client(None, 1, False)
    try:
        assert _run(client, os.getpid) == os.getpid()
        assert set(client.run(task_process_kind).values()) == {THREADS}
    finally:
        client.close()
        cluster.close()


def test_thread_workers_warning_counts_the_workers_in_threads():
    assert thread_workers_warning({"tcp://a:1": PROCESSES}) is None
    line = thread_workers_warning({"tcp://b:1": THREADS, "tcp://a:1": PROCESSES, "tcp://c:1": THREADS})
    assert line is not None and line.startswith("2 of 3 dask worker(s) are daemonic processes (e.g. tcp://b:1)")
