"""The build says what it lost: its closing summary counts quarantine rows per reason with the files
that have most, warns about a dataset with no train episode, and the build exits 1 when a dataset of
the spec yielded no episode (a mistyped topic: ``missing_topic`` for every log), drawing no progress
bar when stderr is not a terminal; ``--version``."""

from __future__ import annotations

import shutil
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pyarrow as pa

from fleetdata.cli import main
from fleetdata.dags.summary import empty_datasets_error, summarize, summary_lines
from fleetdata.schemas.registry import packaged_registry
from tests.builds import source, write_spec


def _quarantine(rows: list[tuple[str, str]]) -> pa.Table:
    return pa.table({"reason": [r for r, _ in rows], "source": [s for _, s in rows]})


def test_the_summary_counts_reasons_names_top_files_and_flags_datasets():
    rows = [("corrupt_frame", "a.bag")] * 3 + [("corrupt_frame", f"f{i}.bag") for i in range(4)]
    rows += [("missing_topic", "typo/x.bag"), ("missing_topic", "typo/y.bag")]
    episodes = pa.table({"dataset": ["fleet", "fleet", "small"], "split": ["train", "eval", "eval"]})
    summary = summarize(episodes, _quarantine(rows), ["fleet", "small", "typo"])
    assert [(r.reason, r.rows, r.files) for r in summary.reasons] == [("corrupt_frame", 7, 5), ("missing_topic", 2, 2)]
    assert summary.reasons[0].top == (("a.bag", 3), ("f0.bag", 1), ("f1.bag", 1))  # most rows, then by name
    assert summary.empty == ("typo",) and summary.no_train == {"small": {"eval": 1}}
    lines = summary_lines(summary, "b/quarantine.parquet")
    assert lines[0] == "quarantine: 9 row(s) in b/quarantine.parquet"
    assert lines[1].split() == "corrupt_frame 7 row(s) in 5 file(s): a.bag (3), f0.bag (1), f1.bag (1), +2 more".split()
    assert "missing_topic" in lines[2] and "typo/x.bag (1), typo/y.bag (1)" in lines[2]
    assert lines[3].startswith("warning: dataset 'small' has no train episode (eval 1)") and len(lines) == 4
    assert "'typo'" in empty_datasets_error(summary)
    # Nothing lost, every dataset with train episodes: nothing to say, exit 0.
    clean = summarize(episodes.slice(0, 1), _quarantine([]), ["fleet"])
    assert summary_lines(clean, "q") == [] and empty_datasets_error(clean) is None
    # A build that stopped before the merges says nothing about them.
    assert summarize(None, None, ["fleet"]) == summarize(None, _quarantine([]), ["typo"])


def test_a_mistyped_topic_and_an_eval_only_dataset_are_said_and_exit_1(sample_dir: Path, tmp_path: Path, capsys):
    root = tmp_path / "logs"
    (root / "scand").mkdir(parents=True)
    (root / "typo").mkdir()
    shutil.copy(sample_dir / "scand/jackal_000.bag", root / "scand")
    shutil.copy(sample_dir / "scand/jackal_000.bag", root / "typo")
    shutil.copytree(sample_dir / "calibration", root / "calibration")
    typo = packaged_registry().document()["datasets"]["scand_jackal"]
    typo.update(id=1000, topics={**typo["topics"], "image": ["/camera/rgb/image_raw/compresed"]})
    jackal = source("scand_jackal", root, glob="scand/*.bag", split="eval")
    cal = "calibration/{robot_instance}.json"
    typo_logs = source("jackal_typo", root, glob="typo/*.bag", robot_instance="jackal-01", calibration=cal)
    spec = write_spec(tmp_path, name="summary", datasets={"jackal_typo": typo}, sources=[jackal, typo_logs])
    # Up to the quarantine merge: the report adds nothing to the summary and takes seconds. No
    # --quiet: stderr is not a terminal here, so no progress bar may reach it.
    argv = ["build", str(spec), "--out", str(tmp_path / "b"), "--workers", "1", "--until", "quarantine"]
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 1, out + err
    lines = out.splitlines()
    [reason] = [line for line in lines if line.strip().startswith("missing_topic")]
    assert "1 row(s) in 1 file(s): typo/jackal_000.bag (1)" in reason
    [warning] = [line for line in lines if line.startswith("warning:")]
    assert "'scand_jackal' has no train episode (eval 1)" in warning
    assert err.strip() == (
        "fleetdata: error: dataset(s) 'jackal_typo' yielded no episode: every log was quarantined (reasons above)"
    )


def test_version_prints_the_package_version():
    proc = subprocess.run([sys.executable, "-m", "fleetdata.cli", "--version"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == f"fleetdata {version('fleetdata')}"
