"""Shared fixtures: one small sample-data set per test session (reduced resolution, 20 s logs) and
``tiny_build``, the one way a test runs a build of it."""

from pathlib import Path
from typing import NamedTuple

import pytest

from fleetdata.dags.runner import BuildReport, run_build
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from tests.builds import write_spec

SMALL = dict(seed=3, minutes=0.34, width=320, height=180)


@pytest.fixture(scope="session")
def sample_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sample")
    generate(SampleDataConfig(out=out, **SMALL), progress=False)
    return out


@pytest.fixture(scope="session")
def sample_manifest(sample_dir: Path) -> dict:
    import json

    return json.loads((sample_dir / "manifest.json").read_text())


class TinyBuild(NamedTuple):
    spec: Path
    out: Path | str
    report: BuildReport


@pytest.fixture(scope="session")
def tiny_build(request, tmp_path_factory):
    """``tiny_build(name, *, out, until, workers, product, processes, **spec)``: write the spec
    ``tests.builds.write_spec(<a fresh folder>, name=name, **spec)`` (the demo sources under
    ``sample_dir`` unless ``root`` or ``sources`` is given) and build it into ``out`` (default
    ``<that folder>/build``) with ``run_build`` (no progress bar, 2 workers unless told). Returns
    ``TinyBuild(spec, out, report)``. Session-scoped, so module fixtures use it too."""

    def build(
        name: str = "t",
        *,
        out: Path | str | None = None,
        until: str | None = None,
        workers: int = 2,
        product: str | None = None,
        processes: bool = True,
        **spec,
    ) -> TinyBuild:
        if "root" not in spec and "sources" not in spec:
            # asked for only here: a test that brings its own logs does not generate the sample
            spec["root"] = request.getfixturevalue("sample_dir")
        folder = tmp_path_factory.mktemp(name)
        path = write_spec(folder, name=name, **spec)
        out = folder / "build" if out is None else out
        report = run_build(
            path, out, workers=workers, product=product, progress=False, processes=processes, until=until
        )
        return TinyBuild(path, out, report)

    return build


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def dask_cluster():
    """Start a real ``dask scheduler`` and one ``dask worker`` process per entry of ``workers``
    (each a working folder, or None for this one; a folder also gets its own TMPDIR and HOME);
    returns the scheduler's address once every worker joined. Stopped after the test."""
    import os
    import subprocess
    import sys

    procs: list[subprocess.Popen] = []

    def start(workers: list[Path | None]) -> str:
        from distributed import Client

        port = free_port()
        dask = str(Path(sys.executable).with_name("dask"))
        # As the README's cluster recipe starts them: workers that may start their task processes.
        env = dict(os.environ, PYTHONPATH=os.getcwd(), DASK_DISTRIBUTED__WORKER__DAEMON="False")
        quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        scheduler = [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"]
        procs.append(subprocess.Popen(scheduler, env=env, **quiet))
        address = f"tcp://127.0.0.1:{port}"
        for home in workers:
            cmd = [dask, "worker", address, "--nthreads", "1", "--no-dashboard"]
            worker_env = env
            if home is not None:
                (home / "tmp").mkdir(parents=True, exist_ok=True)
                cmd += ["--local-directory", str(home)]
                worker_env = dict(env, TMPDIR=str(home / "tmp"), HOME=str(home))
            procs.append(subprocess.Popen(cmd, env=worker_env, cwd=home, **quiet))
        with Client(address, timeout=60) as c:
            c.wait_for_workers(len(workers), timeout=60)
        return address

    yield start
    for p in procs[::-1]:
        p.terminate()
    for p in procs:
        p.wait(timeout=30)
