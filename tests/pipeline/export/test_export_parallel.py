"""The LeRobot export in parallel: the layout is planned from run lengths alone, each data and
video file is one job, and the bytes do not depend on the worker count; at the default limits
they are those of the pre-change single-process exporter (commit d78391a, loaded from git)."""

from __future__ import annotations

import importlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import av
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.export.lerobot import Limits, export_lerobot, plan_layout
from tests.repo_packages import REPO

PRE_CHANGE = "d78391a"  # the last commit with the single-process exporter
EXPORT_MODULES = ("lerobot", "lerobot_source", "lerobot_stats", "lerobot_video")
# small enough that the gappy build below fills several files of each kind and two chunks
SMALL = Limits(data_file_bytes=60_000, video_file_frames=150, episodes_file_bytes=40_000, chunk_files=3)


@pytest.fixture(scope="module")
def build(tiny_build) -> Path:
    _, out, report = tiny_build("export-parallel", only=["fleet", "scand_jackal"], processes=False, until="anchors")
    assert not report.failed
    return out


@pytest.fixture(scope="module")
def gappy(build: Path) -> Path:
    """The build with every 37th frame dropped: each build episode becomes many runs, so many
    LeRobot episodes (and the anchor assignment is read for every one of them)."""
    out = build.parent / "gappy"
    shutil.copytree(build, out)
    for path in sorted((out / "frames").glob("*.parquet")):
        table = pq.read_table(path)
        pq.write_table(table.filter(pc.not_equal(pc.remainder(table.column("tick"), 37), 5)), path)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_plan_layout_closes_files_at_the_limits_and_rolls_chunks():
    runs = [[(0, 4), (10, 4)], [(0, 4), (5, 4), (20, 30)], [(3, 1)]]
    tasks = ["a", "b", "a"]
    limits = Limits(data_file_bytes=1, video_file_frames=10, chunk_files=2)  # one episode per data file
    planned, task_index = plan_layout(runs, tasks, limits)
    assert task_index == {"a": 0, "b": 1}
    assert [(p.source, p.run, p.first_tick, p.length) for p in planned] == [
        (0, 0, 0, 4),
        (0, 1, 10, 4),
        (1, 0, 0, 4),
        (1, 1, 5, 4),
        (1, 2, 20, 30),
        (2, 0, 3, 1),
    ]
    assert [p.task_index for p in planned] == [0, 0, 1, 1, 1, 0]
    assert [p.from_index for p in planned] == [0, 4, 8, 12, 16, 46]
    # a video file is closed by the episode that brings it to 10 frames or more
    assert [p.video_file for p in planned] == [(0, 0)] * 3 + [(0, 1)] * 2 + [(1, 0)]
    assert [p.video_from_frame for p in planned] == [0, 4, 8, 0, 4, 0]
    assert [p.data_file for p in planned] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    assert plan_layout(runs, tasks, limits) == (planned, task_index)


def test_every_worker_count_writes_the_same_bytes(gappy: Path, tmp_path: Path):
    summaries, outputs = [], []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        summaries.append(export_lerobot(gappy, out, split="all", workers=workers, limits=SMALL))
        outputs.append(_files(out))
    assert summaries[0] == summaries[1]
    assert outputs[0].keys() == outputs[1].keys()
    for name in outputs[0]:
        assert outputs[0][name] == outputs[1][name], name
    names = list(outputs[0])
    videos = [n for n in names if n.endswith(".mp4")]
    assert len(videos) >= 4 and len([n for n in names if n.startswith("data/")]) >= 2
    assert len([n for n in names if n.startswith("meta/episodes/")]) >= 2
    assert any("/chunk-001/" in n for n in videos)
    # the files hold exactly the frames and rows the episodes rows say they do
    out = tmp_path / "w2"
    episodes = pa.concat_tables(pq.read_table(p) for p in sorted((out / "meta/episodes").glob("*/*.parquet")))
    rows = episodes.to_pylist()
    assert summaries[0]["episodes"] == len(rows) > 20
    key = "videos/observation.images.front"
    for name in videos:
        chunk, file = int(name.split("/")[2][-3:]), int(name.split("/")[3][5:8])
        members = [r for r in rows if (r[f"{key}/chunk_index"], r[f"{key}/file_index"]) == (chunk, file)]
        with av.open(str(out / name)) as container:
            frames = sum(1 for _ in container.decode(video=0))
        assert frames == sum(r["length"] for r in members) == round(members[-1][f"{key}/to_timestamp"] * 20)
    for path in sorted((out / "data").glob("*/*.parquet")):
        chunk, file = int(path.parent.name[-3:]), int(path.stem[-3:])
        members = [r for r in rows if (r["data/chunk_index"], r["data/file_index"]) == (chunk, file)]
        assert pq.read_metadata(path).num_rows == sum(r["length"] for r in members)
        assert pq.read_metadata(path).num_row_groups == len(members)


def _pre_change_exporter(tmp: Path):
    """The single-process exporter of commit :data:`PRE_CHANGE`, imported from git as package
    ``pre28_export`` (skips where the checkout has no such history)."""
    repo = REPO
    package = tmp / "pre28_export"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    for name in EXPORT_MODULES:
        shown = subprocess.run(
            ["git", "-C", str(repo), "show", f"{PRE_CHANGE}:pipeline/export/{name}.py"], capture_output=True, text=True
        )
        if shown.returncode != 0:
            pytest.skip(f"no git history with commit {PRE_CHANGE}")
        (package / f"{name}.py").write_text(shown.stdout.replace("fleetdata.pipeline.export", "pre28_export"))
    sys.path.insert(0, str(tmp))
    try:
        return importlib.import_module("pre28_export.lerobot")
    finally:
        sys.path.remove(str(tmp))


def test_default_limits_write_the_pre_change_exporters_bytes(gappy: Path, tmp_path: Path, capsys):
    from fleetdata.cli import main

    old = _pre_change_exporter(tmp_path / "code")
    try:
        old.export_lerobot(gappy, tmp_path / "old", split="all")
    finally:
        for name in EXPORT_MODULES:
            sys.modules.pop(f"pre28_export.{name}", None)
        sys.modules.pop("pre28_export", None)
    cli = ["export", "lerobot", str(gappy), str(tmp_path / "new"), "--split", "all", "--workers", "2", "--quiet"]
    assert main([*cli, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] > 20
    before, after = _files(tmp_path / "old"), _files(tmp_path / "new")
    assert before.keys() == after.keys()
    for name in before:
        if name != "meta/info.json":
            assert before[name] == after[name], name
    # info.json changed since on purpose only in the video feature's info (LeRobot's keys, issue #30)
    old_info, new_info = (json.loads(files["meta/info.json"]) for files in (before, after))
    for info in (old_info, new_info):
        del info["features"]["observation.images.front"]["info"]
    assert old_info == new_info


def test_a_failing_job_fails_the_export_and_leaves_nothing(gappy: Path, tmp_path: Path):
    broken = tmp_path / "broken"
    shutil.copytree(gappy, broken)
    path = sorted((broken / "frames").glob("*.parquet"))[-1]
    table = pq.read_table(path)
    jpegs = table.column("jpeg").to_pylist()
    jpegs[len(jpegs) // 2] = b"\xff\xd8 not a jpeg"
    column = table.schema.get_field_index("jpeg")
    pq.write_table(table.set_column(column, "jpeg", pa.array(jpegs, table.schema.field(column).type)), path)
    out = tmp_path / "out"
    with pytest.raises(ValueError):
        export_lerobot(broken, out, split="all", workers=2, limits=SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]
