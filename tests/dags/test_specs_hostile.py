"""Broken build specs and failures of the build's own storage, through the real ``fleetdata`` CLI
(a subprocess): each is one ``fleetdata: error:`` line on stderr, a non-zero exit and no
traceback; a YAML alias bomb answers within 5 s. Storage failures are real: a full tmpfs (when
this machine may mount one), a moto S3 server on loopback with a missing bucket, a closed port and
a server stopped mid-build; after each, nothing half-written is visible and a rerun finishes."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import free_port

from fleetdata.cli import main
from fleetdata.dags.graph import PRODUCTS
from fleetdata.dags.params import PRODUCT_NAMES
from fleetdata.schemas.bounded_yaml import YamlError, load_yaml
from tests.builds import ALL_TRAIN, source, write_spec

S3_ENV = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
SPLIT = ALL_TRAIN["split"]


def _laughs(levels: int = 9, width: int = 10) -> str:
    """The 'billion laughs' document: width**levels strings from a few hundred bytes."""
    lines = [f"l0: &l0 [{', '.join(['lol'] * width)}]"]
    lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]" for i in range(1, levels + 1)]
    return "\n".join(lines) + "\n"


def _cli(*args: str, env: dict | None = None, timeout: float = 300) -> tuple[subprocess.CompletedProcess, float]:
    start = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "fleetdata.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )
    return proc, time.monotonic() - start


def _one_error(proc: subprocess.CompletedProcess) -> str:
    """The one error line of a failed run (library warnings, e.g. dask's, may precede it)."""
    assert proc.returncode != 0, proc.stdout
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and errors[0].startswith("fleetdata: error: "), proc.stderr
    return errors[0]


@pytest.fixture(scope="module")
def logs(sample_dir: Path, tmp_path_factory) -> Path:
    """A root holding one SCAND-Jackal bag and its calibration (a short build)."""
    root = tmp_path_factory.mktemp("specs-logs")
    (root / "scand").mkdir()
    shutil.copy(sample_dir / "scand/jackal_000.bag", root / "scand")
    shutil.copytree(sample_dir / "calibration", root / "calibration")
    return root


def _broken_specs(tmp: Path, logs: Path) -> dict[str, tuple[Path, str, list[str]]]:
    """name -> (spec, what its error names, extra CLI args)."""
    ok = [source("scand_jackal", logs)]
    cases: dict[str, tuple[Path, str, list[str]]] = {}

    def add(name: str, text: str | bytes, names: str, *args: str) -> None:
        path = tmp / f"{name}.yaml"
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        cases[name] = (path, names, list(args))

    def spec(**doc) -> str:
        return yaml.safe_dump({"name": "hostile", "sources": ok, "params": {"split": SPLIT}, **doc})

    add("laughs", _laughs() + yaml.safe_dump({"sources": ok}), "aliases expand")
    add("laughs_in_sources", _laughs() + "sources: [*l9]\n", "aliases expand")
    add("recursive_alias", "sources: &s [*s]\n", "recursive")
    add("binary", bytes(range(256)) * 8, "not UTF-8")
    add("nul_bytes", b"sources: []\n\x00\x00\x00", "invalid YAML")
    add("not_yaml", "sources: [unclosed\n  - {", "invalid YAML")
    add("split_nan", spec(params={"split": {**SPLIT, "val": float("nan")}}), "params.split.val")
    add("split_inf", spec(params={"split": {**SPLIT, "test": float("inf")}}), "params.split.test")
    add("split_negative", spec(params={"split": {**SPLIT, "eval": -0.1}}), "params.split.eval")
    add("split_over_one", spec(params={"split": {"val": 0.6, "test": 0.6, "eval": 0.0}}), "params.split")
    add("split_string", spec(params={"split": {**SPLIT, "val": "10%"}}), "params.split.val")
    add("split_typo", spec(params={"split": {"vall": 0.1}}), "params.split.vall")
    add("timeline_float_int", spec(params={"timeline": {"tick_ns": 5.0e7}}), "params.timeline.tick_ns")
    add("timeline_zero_tick", spec(params={"timeline": {"tick_ns": 0}}), "params.timeline.tick_ns")
    add("labels_bool", spec(params={"labels": {"keep_reversing": "yes"}}), "params.labels.keep_reversing")
    add("labels_share", spec(params={"labels": {"gps_min_goal_share": 2}}), "params.labels.gps_min_goal_share")
    add("anchors_k", spec(params={"anchors": {"k": 0}}), "params.anchors.k")
    add("video_quality", spec(params={"video": {"jpeg_quality": 101}}), "params.video.jpeg_quality")
    add("shards_targets", spec(params={"shards": {"chunk_targets": 10**6}}), "params.shards")
    add("prefs_offsets", spec(params={"preferences": {"pair_offsets_ticks": [3, 1]}}), "params.preferences")
    add("unknown_section", spec(params={"normalise": {}}), "params.normalise")
    add("unknown_product", spec(params={"product": "everything"}), "params.product")
    add("missing_root", spec(sources=[source("scand_jackal", tmp / "nowhere")]), "does not exist")
    (tmp / "loop").symlink_to(tmp / "loop")
    add("symlink_loop_root", spec(sources=[source("scand_jackal", tmp / "loop")]), "Symlink loop")
    add("file_root", spec(sources=[source("scand_jackal", logs / "scand/jackal_000.bag")]), "is not a folder")
    add("dotdot_glob", spec(sources=[source("scand_jackal", logs / "scand", glob="../scand/*.bag")]), "leaves its root")
    add("matches_nothing", spec(sources=[source("scand_jackal", logs, glob="nothing/*.bag")]), "match no logs")
    add("out_inside_root", spec(), "is inside", "--out", str(logs / "build"))
    add("out_holds_root", spec(), "holds", "--out", str(logs.parent))
    # Unknown or mistyped keys anywhere: one line naming the file and the key, never a Python TypeError.
    jackal = source("scand_jackal", logs)
    add("source_key_typo", spec(sources=[{**jackal, "calibraton": "x"}]), "sources[0] has unknown key(s) calibraton")
    add("spec_key_typo", spec(param={}), "the spec has unknown key(s) param")
    add("template_typo", spec(sources=[{**jackal, "robot_instance": "{robot}"}]), "unknown name {robot}")
    add("glob_not_string", spec(sources=[{**jackal, "glob": 5}]), "sources[0] glob must be a string")
    husky = {"id": 1000, "name": "husky", "description": "x", "max_speed_mps": 1, "max_yaw_rate_radps": 1}
    add("embodiment_key", spec(embodiments=[{**husky, "wheels": 4}]), "embodiment 'husky' has unknown key(s) wheels")
    add("embodiment_lacks", spec(embodiments=[{"id": 1000, "name": "husky"}]), "embodiment 'husky' lacks description")
    entry = {"id": 1000, "adapter": "ros1_bag", "embodiment": "jackal", "topics": {"odom": ["/odom"]}}
    add("normalization_key", spec(datasets={"d": {**entry, "normalization": {"quantile": 0.9, "scal_m": 1}}}), "scal_m")
    add("topics_string", spec(datasets={"d": {**entry, "topics": {"odom": "/odom"}}}), "topics must map roles")
    add("dataset_lacks", spec(datasets={"d": {"id": 1000, "embodiment": "jackal"}}), "dataset 'd' lacks adapter")
    (tmp / "bomb_registry.yaml").write_text(_laughs() + "embodiments: []\n")
    add("registry_laughs", spec(registry=["bomb_registry.yaml"]), "aliases expand")
    return cases


CASES = [
    *("laughs laughs_in_sources recursive_alias binary nul_bytes not_yaml registry_laughs".split()),
    *("split_nan split_inf split_negative split_over_one split_string split_typo timeline_float_int".split()),
    *("timeline_zero_tick labels_bool labels_share anchors_k video_quality shards_targets prefs_offsets".split()),
    *("unknown_section unknown_product missing_root symlink_loop_root file_root dotdot_glob".split()),
    *("matches_nothing out_inside_root out_holds_root".split()),
    *("source_key_typo spec_key_typo template_typo glob_not_string embodiment_key embodiment_lacks".split()),
    *("normalization_key topics_string dataset_lacks".split()),
]


# Through a subprocess of the CLI (each pays seconds of imports); the rest through its main() in
# this process, the same code path, where a traceback would fail the test as an exception.
SUBPROCESS = {"laughs", "binary", "missing_root", "out_inside_root"}


@pytest.mark.parametrize("case", CASES)
def test_a_broken_spec_is_one_line_and_a_non_zero_exit(case: str, logs: Path, tmp_path: Path, capsys):
    spec, names, args = _broken_specs(tmp_path, logs)[case]
    argv = ["build", str(spec), *(args or ["--out", str(tmp_path / "build")]), "--workers", "1", "--quiet"]
    if case in SUBPROCESS:
        proc, seconds = _cli(*argv, timeout=120)
        assert seconds < 5 or not case.startswith("laughs"), f"{case} took {seconds:.1f} s"
    else:
        rc = main(argv)
        proc = subprocess.CompletedProcess(argv, rc, *capsys.readouterr())
    line = _one_error(proc)
    assert names in line and proc.returncode == 1, line
    # No file written (the CLI may have made the empty build folder it checked for writing).
    assert not [p for p in (tmp_path / "build").rglob("*") if p.is_file()]
    assert sorted(p.name for p in logs.iterdir()) == ["calibration", "scand"]


def test_the_alias_bound_is_by_expansion_not_by_alias():
    """Anchors and aliases that stay small are fine (a shared source entry); expansion counts."""
    shared = "base: &b {dataset: fleet, root: r, glob: '*'}\nsources: [*b, *b, {<<: *b, glob: 'x/*'}]\n"
    doc = load_yaml(shared, "f")
    assert doc["sources"][0] == doc["sources"][1] and doc["sources"][2]["glob"] == "x/*"
    start = time.monotonic()
    with pytest.raises(YamlError, match="aliases expand"):
        load_yaml(_laughs(levels=30, width=30), "bomb.yaml")
    assert time.monotonic() - start < 1
    load_yaml(_laughs(levels=3, width=10), "small.yaml")  # 1,111 nodes expanded: under the bound


def test_the_product_names_agree_with_the_graph():
    assert PRODUCT_NAMES == tuple(PRODUCTS)


def test_a_file_where_the_build_folder_goes_and_a_read_only_build(logs: Path, tmp_path: Path):
    spec = write_spec(tmp_path, sources=[source("scand_jackal", logs)], params=ALL_TRAIN)
    (tmp_path / "plain").write_text("a file")
    proc, _ = _cli("build", str(spec), "--out", str(tmp_path / "plain/build"), "--quiet")
    assert "cannot write to" in _one_error(proc)
    ro = tmp_path / "ro"
    ro.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)], capture_output=True).returncode:
        pytest.skip("this machine may not mount a tmpfs (the read-only build folder needs one)")
    try:
        proc, _ = _cli("build", str(spec), "--out", str(ro / "build"), "--quiet")
        assert "Read-only file system" in _one_error(proc)
    finally:
        subprocess.run(["umount", str(ro)], check=True)


@pytest.mark.slow
def test_a_full_disk_stops_the_build_and_a_rerun_finishes_it(logs: Path, tmp_path: Path):
    """A 2 MiB tmpfs fills during the build: one line, no temporary file left, no manifest; the
    same build after the disk grows finishes and validates."""
    spec = write_spec(tmp_path, sources=[source("scand_jackal", logs)], params=ALL_TRAIN)
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("this machine may not mount a tmpfs (the full disk needs one)")
    try:
        proc, _ = _cli("build", str(spec), "--out", str(disk / "b"), "--workers", "2", "--quiet")
        assert "No space left on device" in _one_error(proc)
        assert not (disk / "b/manifest.json").exists() and not list((disk / "b").rglob(".*.tmp"))
        subprocess.run(["mount", "-o", "remount,size=300m", str(disk)], check=True)
        proc, _ = _cli("build", str(spec), "--out", str(disk / "b"), "--workers", "2", "--quiet")
        assert proc.returncode == 0 and "quarantine:" not in proc.stdout, proc.stderr
        assert _cli("validate", str(disk / "b"))[0].returncode == 0
    finally:
        subprocess.run(["umount", str(disk)], check=True)


class _Moto:
    """A moto S3 server on a loopback port, started and stopped by the test."""

    def __init__(self, port: int):
        self.port, self.proc = port, None
        self.env = {**S3_ENV, "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        import socket

        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return
            except OSError:
                time.sleep(0.1)
        raise TimeoutError("moto did not start")

    def mkbucket(self, name: str) -> None:
        code = f"import s3fs; s3fs.S3FileSystem().mkdir({name!r})"
        subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, **self.env})

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=30)
            self.proc = None


@pytest.fixture
def moto():
    server = _Moto(free_port())
    server.start()
    try:
        yield server
    finally:
        server.stop()


def test_a_missing_bucket_is_one_line(moto: _Moto, logs: Path, tmp_path: Path):
    spec = write_spec(tmp_path, sources=[source("scand_jackal", logs)], params=ALL_TRAIN)
    proc, _ = _cli("build", str(spec), "--out", "s3://no-such-bucket/b", "--workers", "1", "--quiet", env=moto.env)
    assert "no such bucket" in _one_error(proc)
    remote_logs = [source("scand_jackal", "s3://no-such-bucket/logs")]
    remote = write_spec(tmp_path, name="remote", sources=remote_logs, params=ALL_TRAIN)
    proc, _ = _cli("build", str(remote), "--out", str(tmp_path / "b"), "--workers", "1", "--quiet", env=moto.env)
    assert "does not exist" in _one_error(proc)


def test_an_endpoint_that_is_down_is_one_line(logs: Path, tmp_path: Path):
    spec = write_spec(tmp_path, sources=[source("scand_jackal", logs)], params=ALL_TRAIN)
    closed = {**S3_ENV, "AWS_ENDPOINT_URL": f"http://127.0.0.1:{free_port()}"}  # nobody listens
    proc, seconds = _cli("build", str(spec), "--out", "s3://bucket/b", "--workers", "1", "--quiet", env=closed)
    assert "does not answer" in _one_error(proc) and seconds < 120


@pytest.mark.slow
def test_a_store_stopped_mid_build_is_one_line_and_a_rerun_finishes(moto: _Moto, logs: Path, tmp_path: Path):
    spec = write_spec(tmp_path, sources=[source("scand_jackal", logs)], params=ALL_TRAIN)
    moto.mkbucket("mid")
    args = ["build", str(spec), "--out", "s3://mid/b", "--workers", "2", "--quiet"]
    build = subprocess.Popen(
        [sys.executable, "-m", "fleetdata.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **moto.env},
    )
    time.sleep(10)  # the cluster is up and tasks are writing
    moto.stop()
    stdout, stderr = build.communicate(timeout=300)
    proc = subprocess.CompletedProcess(args, build.returncode, stdout, stderr)
    assert "does not answer" in _one_error(proc)
    moto.start()  # moto keeps nothing: a fresh, empty store
    moto.mkbucket("mid")
    proc, _ = _cli(*args, env=moto.env)
    assert proc.returncode == 0, proc.stderr
    assert _cli("validate", "s3://mid/b", env=moto.env)[0].returncode == 0
