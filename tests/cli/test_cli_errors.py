"""Usage and runtime errors of the command line are one line and the right exit status, and
sample-data never writes over what it did not make."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fleetdata.cli import main
from fleetdata.dags.runner import BuildArgumentError, run_build
from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.loaders import ShardReadError, load_index
from fleetdata.pipeline.sample_data import generate as gen
from fleetdata.pipeline.sample_data.generate import OutputFolderError, SampleDataConfig, check_output_folder, plan_logs
from tests.builds import source, write_spec


def _spec(tmp: Path, root: str = "data") -> Path:
    """Every bag under ``root`` as SCAND Jackal logs, without calibration."""
    return write_spec(tmp, sources=[source("scand_jackal", root, glob="*.bag", calibration=None)])


def _one_error_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0], text
    return lines[0]


def test_an_unknown_until_stage_is_a_usage_error(tmp_path: Path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "fleetdata.cli",
            "build",
            str(_spec(tmp_path)),
            "--out",
            str(tmp_path / "b"),
            "--until",
            "bogus",
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "'bogus'" in _one_error_line(proc.stderr)


@pytest.mark.parametrize("workers", ["-3", "0"])
def test_workers_below_one_is_a_usage_error(tmp_path: Path, capsys, workers):
    with pytest.raises(SystemExit) as exc:
        main(["build", str(_spec(tmp_path)), "--out", str(tmp_path / "b"), "--workers", workers])
    assert exc.value.code == 2
    assert "--workers" in _one_error_line(capsys.readouterr().err)
    with pytest.raises(BuildArgumentError):
        run_build(_spec(tmp_path), tmp_path / "b", workers=int(workers))


def test_an_unreachable_scheduler_is_one_line_within_seconds(tmp_path: Path, capsys):
    (tmp_path / "data").mkdir()  # a root that does not exist, or matches nothing, is a spec error first
    (tmp_path / "data/a.bag").write_bytes(b"")
    spec = _spec(tmp_path, str(tmp_path / "data"))
    start = time.monotonic()
    rc = main(["build", str(spec), "--out", str(tmp_path / "b"), "--scheduler", "tcp://127.0.0.1:1", "--quiet"])
    assert rc == 1 and time.monotonic() - start < 20
    assert "tcp://127.0.0.1:1" in _one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    "argv, names",
    [
        (["bench", "video", "--build", "b"], "--build is for `bench loader` only"),  # it has no build input
        (["bench", "scale", "--n", "5"], "--n is for `bench anchors` only"),
        (["bench", "loader", "--sizes", "1,2"], "--sizes is for `bench e2e` only"),
    ],
)
def test_a_bench_option_the_benchmark_would_ignore_is_a_usage_error(capsys, argv, names):
    assert main(argv) == 2
    assert names in _one_error_line(capsys.readouterr().err)


def test_relative_roots_resolve_on_the_client(tmp_path: Path, monkeypatch):
    (tmp_path / "data").mkdir()
    (tmp_path / "data/a.bag").write_bytes(b"")
    spec = _spec(tmp_path)
    monkeypatch.chdir(tmp_path)
    loaded = load_spec(Path(spec.name))
    assert loaded.sources[0].root == tmp_path.resolve() / "data"
    monkeypatch.chdir("/")  # where the spec was loaded counts, not where the sources are listed
    [ref] = resolve_sources(loaded)
    assert ref.path.is_absolute() and ref.path == tmp_path.resolve() / "data/a.bag" and ref.source == "a.bag"
    assert spec.exists()


@pytest.mark.parametrize(
    "text",
    [
        "{not json",
        "[1, 2]",
        '{"fleetdata.shard_index": 1, "split": "train", "format": "wds", "shards": [{"name": "x"}]}',
    ],
)
def test_a_garbage_shard_index_is_a_read_error_naming_it(tmp_path: Path, text):
    index = tmp_path / "shards/wds/train.index.json"
    index.parent.mkdir(parents=True)
    index.write_text(text)
    with pytest.raises(ShardReadError, match="train.index.json"):
        load_index(str(tmp_path), "train")


def test_sample_data_refuses_a_non_empty_folder_it_did_not_make(tmp_path: Path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    rc = main(["sample-data", str(out), "--only", "gnm", "--width", "64", "--height", "36", "--quiet"])
    assert rc == 1 and "--force" in _one_error_line(capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_sample_data_never_replaces_a_file_it_did_not_write_even_with_force(tmp_path: Path):
    cfg = SampleDataConfig(out=tmp_path, minutes=0.34, width=64, height=36, datasets=("scand",), force=True)
    jobs = plan_logs(cfg)
    check_output_folder(tmp_path, jobs, force=True)  # empty
    (tmp_path / "other.txt").write_text("kept")
    check_output_folder(tmp_path, jobs, force=True)  # not in the way
    (tmp_path / "scand").mkdir()
    (tmp_path / "scand/jackal_000.bag").write_text("someone's bag")
    with pytest.raises(OutputFolderError, match="jackal_000.bag"):
        gen.generate(cfg, progress=False)
    assert (tmp_path / "scand/jackal_000.bag").read_text() == "someone's bag"
    # Listed in its own manifest there: its own to replace.
    (tmp_path / "manifest.json").write_text(
        json.dumps({"generator": gen.GENERATOR, "writing": ["scand/jackal_000.bag"]})
    )
    check_output_folder(tmp_path, jobs, force=False)


class _Recorder:
    """A stand-in progress bar recording each update."""

    updates: list[int] = []

    def __init__(self, *args, disable: bool = False, **kwargs):
        self.disable = disable

    def update(self, n: int) -> None:
        self.updates.append(n)

    def close(self) -> None:
        pass


def test_sample_data_progress_moves_per_frame_and_reruns_into_its_own_folder(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(gen, "tqdm", _Recorder)
    monkeypatch.setattr(_Recorder, "updates", [])
    cfg = SampleDataConfig(out=tmp_path, minutes=0.34, width=64, height=36, datasets=("gnm",), workers=1)
    manifest = gen.generate(cfg, progress=True)
    frames = gen._job_frames(plan_logs(cfg)[0])
    assert sum(_Recorder.updates) == frames and _Recorder.updates.count(1) >= frames - 1
    before = (tmp_path / "manifest.json").read_bytes()
    assert gen.generate(cfg, progress=False) == manifest  # its own folder: no --force needed
    assert (tmp_path / "manifest.json").read_bytes() == before
