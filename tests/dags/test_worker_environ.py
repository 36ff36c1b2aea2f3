"""The build's LocalCluster: its workers run with the environment a stage has alone (glibc's own
malloc thresholds, since dask's nanny sets one that makes large buffers cost a mapping each, and
thread pools sized to their share of the cores), a build on an existing cluster warns about
workers that lack it, and the cluster leaves dask's usual port 8787 to others."""

from __future__ import annotations

import logging
import os
import socket
import warnings

import dask
from distributed import Client, LocalCluster

from fleetdata.dags.runner import (
    THREAD_VARIABLES,
    _client,
    local_cluster,
    slow_worker_settings,
    worker_environ,
    worker_settings,
)


def test_worker_environ_unsets_the_malloc_threshold_and_shares_the_cores():
    assert dask.config.get("distributed.nanny.pre-spawn-environ")["MALLOC_TRIM_THRESHOLD_"] is not None  # dask's
    env = worker_environ(2, cores=8)
    assert env["MALLOC_TRIM_THRESHOLD_"] is None
    assert env["OMP_NUM_THREADS"] == env["OPENBLAS_NUM_THREADS"] == env["MKL_NUM_THREADS"] == "4"
    assert worker_environ(16, cores=8)["OMP_NUM_THREADS"] == "1"
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MY_VAR": "x"}):
        assert worker_environ(1, cores=1)["MY_VAR"] == "x"  # a user's own entries are kept


def test_the_builds_local_cluster_starts_workers_without_the_threshold(monkeypatch):
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    client, cluster = _client(None, 1, True)
    try:
        (env,) = client.run(worker_settings).values()
        assert env == {"MALLOC_TRIM_THRESHOLD_": None}
    finally:
        client.close()
        cluster.close()


def test_the_threshold_this_process_carries_does_not_reach_the_workers_and_stays_here(monkeypatch):
    # As the shell, or an earlier cluster's nanny in this process, leaves it.
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    for name in THREAD_VARIABLES:  # set here, they would win over the config (an earlier plain LocalCluster sets them)
        monkeypatch.delenv(name, raising=False)
    before = dict(os.environ)
    with local_cluster(1) as cluster, Client(cluster) as client:
        (env,) = client.run(worker_settings, ("MALLOC_TRIM_THRESHOLD_", *THREAD_VARIABLES)).values()
    assert env["MALLOC_TRIM_THRESHOLD_"] is None
    assert {env[k] for k in THREAD_VARIABLES} == {worker_environ(1)["OMP_NUM_THREADS"]}
    # The nanny set its variables (PYTHONHASHSEED too) here to spawn the worker: all undone.
    assert dict(os.environ) == before


def test_a_cluster_started_after_one_with_dasks_environment_gets_its_own(monkeypatch):
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    daskish = {k: str(v) for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()}
    with local_cluster(1, environ=daskish) as theirs, local_cluster(1) as ours:
        assert "MALLOC_TRIM_THRESHOLD_" not in os.environ
        with Client(theirs) as client:
            (env,) = client.run(worker_settings).values()
            assert env == {"MALLOC_TRIM_THRESHOLD_": "65536"}
        with Client(ours) as client:
            (env,) = client.run(worker_settings).values()
            assert env == {"MALLOC_TRIM_THRESHOLD_": None}


def test_a_build_on_a_cluster_with_the_threshold_warns_naming_the_fix(monkeypatch, caplog):
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    # dask's default nanny environment, as `dask worker` starts workers
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with caplog.at_level(logging.WARNING, logger="fleetdata.dags.runner"):
            client, none = _client(cluster.scheduler_address, None, True)
            client.close()
    assert none is None
    (line,) = [r.getMessage() for r in caplog.records if "MALLOC_TRIM_THRESHOLD_" in r.getMessage()]
    assert "1 of 1 dask worker(s) run with MALLOC_TRIM_THRESHOLD_=65536" in line
    assert "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null" in line


def test_slow_worker_settings_counts_the_workers_with_a_slow_setting():
    environs = {"tcp://b:1": {"MALLOC_TRIM_THRESHOLD_": "65536"}, "tcp://a:1": {"MALLOC_TRIM_THRESHOLD_": None}}
    (line,) = slow_worker_settings(environs)
    assert line.startswith("1 of 2 dask worker(s) run with MALLOC_TRIM_THRESHOLD_=65536 (e.g. tcp://b:1)")
    assert slow_worker_settings({"tcp://a:1": {"MALLOC_TRIM_THRESHOLD_": None}}) == []


def test_the_builds_cluster_starts_quietly_while_port_8787_is_held():
    with socket.socket() as held:
        try:
            held.bind(("", 8787))
            held.listen()
        except OSError:
            pass  # someone else holds it: the same case
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with local_cluster(1, processes=False):
                pass
    assert not [w for w in caught if "8787" in str(w.message)]
