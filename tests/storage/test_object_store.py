"""Builds on object storage: sources and build in a real S3-compatible server (moto's standalone
server on a free loopback port, as s3fs's own tests run it), workers without a shared disk.

Checks: a build from ``s3://`` sources into an ``s3://`` build has the same manifest bytes as the
local build of the same logs; ``validate`` passes on its URL; its shards stream from the same
store; a no-op rebuild reads no source again (stat cache: ETags) and skips every task; a
changed object re-runs what depends on it; a second build into the same URL is refused; and a
dask scheduler with two worker processes, each in its own working folder with its own temporary
folder and nothing of the client's, completes the build.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import s3fs
from conftest import free_port

from fleetdata.cli import main
from fleetdata.dags.fingerprints import signatures
from fleetdata.dags.lock import BuildLocked, ObjectLock
from fleetdata.dags.manifest import validate_build
from fleetdata.dags.runner import run_build
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.loaders.stream import ShardStream, StreamConfig
from fleetdata.storage.digest import tree_sha256
from fleetdata.storage.store import Store, tree_signature
from tests.builds import write_spec

# A fleet log set (MCAP, video, interventions) and a ROS1 bag set keep the test short.
DATASETS = ("fleet", "scand_jackal")


def _wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 60) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(f"nothing listens on port {port} after {timeout_s} s")


S3_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}


@pytest.fixture(scope="module")
def s3_endpoint():
    """A moto S3 server on 127.0.0.1 for this module, its endpoint in the environment of this
    process and of every process it starts (workers find the store as a cluster's would)."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    endpoint = f"http://127.0.0.1:{port}"
    saved = {k: os.environ.get(k) for k in [*S3_ENV, "AWS_ENDPOINT_URL"]}
    os.environ.update(S3_ENV, AWS_ENDPOINT_URL=endpoint)
    try:
        _wait_for_port(port, proc)
        s3fs.S3FileSystem.clear_instance_cache()
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture(scope="module")
def s3_sources(s3_endpoint, sample_dir: Path, tmp_path_factory) -> tuple[str, Path]:
    """(the URL of a copy of the fleet and SCAND-Jackal sample logs in a bucket, a local copy)."""
    local = tmp_path_factory.mktemp("objstore-logs")
    for sub in ("fleet", "scand", "calibration"):
        shutil.copytree(sample_dir / sub, local / sub)
    fs = s3fs.S3FileSystem()
    fs.mkdir("fleet-logs")
    fs.put(str(local) + "/", "fleet-logs/data", recursive=True)
    return "s3://fleet-logs/data", local


def test_a_build_from_s3_into_s3_matches_the_local_build(s3_sources, tmp_path: Path, tiny_build):
    url, local = s3_sources
    build = "s3://fleet-builds/demo"
    s3fs.S3FileSystem().mkdir("fleet-builds")
    spec, _, remote = tiny_build("objstore", root=url, only=DATASETS, out=build)
    assert not remote.failed, remote.failed[:1]
    reference = tiny_build("objstore", root=local, only=DATASETS, out=tmp_path / "local").report
    store = Store(build)
    assert store.read_bytes("manifest.json") == (tmp_path / "local/manifest.json").read_bytes()
    assert validate_build(build) == [] and main(["validate", build]) == 0
    assert remote.timings["sources"]["hashed"] == remote.timings["sources"]["locations"] > 0
    assert not store.exists(".lock")

    # The shards stream from the store; the same samples as the local build's.
    def stream(source: str) -> list[tuple[str, int]]:
        samples = ShardStream(source, config=StreamConfig(shuffle=False))
        return [(s["episode_id"], int(s["tick"])) for s in samples]

    assert stream(build) == stream(str(tmp_path / "local")) != []

    # A no-op rebuild: nothing read again (ETags unchanged), every task skipped.
    again = run_build(spec, build, workers=2, progress=False)
    assert again.timings["sources"]["hashed"] == 0 and all(r.skipped for r in again.results)

    # A damaged artefact is found by validate and re-made by the next build.
    victim = next(p for p in store.find("timeline"))
    store.write_bytes(victim, store.read_bytes(victim)[:-10])
    assert any(victim in p for p in validate_build(build))
    fixed = run_build(spec, build, workers=2, progress=False)
    assert any(not r.skipped for r in fixed.results) and not fixed.failed
    assert validate_build(build) == []
    assert reference.results and not reference.failed


def test_a_second_build_into_the_same_url_is_refused(s3_endpoint):
    fs = s3fs.S3FileSystem()
    fs.mkdir("lock-test")
    store = Store("s3://lock-test/b")
    store.write_bytes(".lock", json.dumps({"host": "elsewhere", "pid": 1}).encode())
    with pytest.raises(BuildLocked, match="host elsewhere"):
        with ObjectLock(store):
            pass
    store.rm(".lock")
    with ObjectLock(store):
        with pytest.raises(BuildLocked):
            with ObjectLock(Store("s3://lock-test/b")):
                pass
    assert not store.exists(".lock")


def test_workers_without_the_clients_folders_build_into_s3(s3_sources, tmp_path: Path, dask_cluster):
    """Scheduler and two workers as separate processes, each worker in its own working folder
    (and temporary folder); the client's spec and working folder are nowhere they can see."""
    url, _ = s3_sources
    homes = [tmp_path / "worker0", tmp_path / "worker1"]
    address = dask_cluster(homes)
    from distributed import Client

    with Client(address, timeout=60) as c:
        assert sorted(c.run(os.getcwd).values()) == sorted(str(h) for h in homes)
    client_dir = tmp_path / "client"
    client_dir.mkdir()
    spec = write_spec(client_dir, root=url, only=DATASETS, name="objstore")
    s3fs.S3FileSystem().mkdir("cluster-builds")
    report = run_build(spec, "s3://cluster-builds/demo", scheduler=address, progress=False)
    assert not report.failed, report.failed[:1]
    assert validate_build("s3://cluster-builds/demo") == []
    assert sorted(p.name for p in client_dir.iterdir()) == ["objstore.yaml"]  # nothing written beside the client
    for home in homes:  # each worker's task folders were temporary and are gone
        assert not list((home / "tmp").glob("fleetdata-task-*"))


def test_remote_sources_hash_and_sign_like_their_local_copies(s3_sources, tmp_path: Path):
    url, local = s3_sources
    remote_refs = resolve_sources(load_spec(write_spec(tmp_path, root=url, only=DATASETS, name="objstore")))
    local_refs = resolve_sources(load_spec(write_spec(tmp_path, root=local, only=DATASETS, name="objstore")))
    assert [r.source for r in remote_refs] == [r.source for r in local_refs] != []
    assert any(r.path.endswith(".bag") for r in remote_refs) and any("fleet/" in r.path for r in remote_refs)
    for r, lr in zip(remote_refs, local_refs):
        assert tree_sha256(r.path) == tree_sha256(lr.path)
    locations = [r.path for r in remote_refs] + [r.calibration for r in remote_refs]
    listed = signatures(locations)  # one listing per bucket
    assert listed == {loc: tree_signature(loc) for loc in locations}
    assert signatures([f"{url}/scand/nothing.bag"]) == {f"{url}/scand/nothing.bag": None}
