"""The report from per-source partials: merging is associative and order-independent to the byte
and equals the partial of all sources at once; the report's exact numbers equal a recomputation
from the build's files (numpy / pyarrow) and its quantiles are within the sketch's stated bound; a
standalone report equals the build's; and on an object store the report task fetches partials,
never a timeline, sample or frame file."""

from __future__ import annotations

import json
import random
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import fsspec
import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.cli import main
from fleetdata.dags import stages as st
from fleetdata.dags.graph import STAGES
from fleetdata.dags.manifest import validate_build
from fleetdata.dags.tasks import Task, TaskResult, execute
from fleetdata.pipeline.report import partials as rpt
from fleetdata.pipeline.report import stage as report_stage
from fleetdata.pipeline.report.data import HISTOGRAMS, STOP_SPEED_MPS
from fleetdata.pipeline.report.stage import build_report, min_takeover_s
from fleetdata.schemas import layout
from fleetdata.schemas.registry import load_datasets, packaged_registry
from fleetdata.storage.store import Store

DATASETS = ("fleet", "scand_jackal")  # fleet: control mode, GPS goals; Jackal: a second dataset
NAME = {d.id: d.name for d in load_datasets().values()}


@pytest.fixture(scope="module")
def build(tiny_build) -> Path:
    """A real pipeline build (report_parts and report included) of the fleet and Jackal logs."""
    _, out, report = tiny_build("partials", only=DATASETS, processes=False)
    assert not report.failed
    return out


def _parts(root: Path) -> list[rpt.Partial]:
    paths = sorted((root / "report_parts").glob("*.arrow"))
    assert len(paths) >= 3  # enough sources to group in several ways
    return [rpt.read_partial(p) for p in paths]


def _min_s(root: Path) -> float:
    return min_takeover_s(json.loads((root / "manifest.json").read_text()))


# --- merging ------------------------------------------------------------------------------------


def test_merge_is_associative_and_order_independent_to_the_byte(build: Path):
    parts = _parts(build)
    expected = rpt.partial_bytes(rpt.merge_partials(parts))
    rng = random.Random(5)
    for _ in range(4):
        order = rng.sample(parts, len(parts))
        assert rpt.partial_bytes(rpt.merge_partials(order)) == expected
        cut = rng.randrange(1, len(parts))
        nested = rpt.merge_partials([rpt.merge_partials(order[:cut]), rpt.merge_partials(order[cut:])])
        assert rpt.partial_bytes(nested) == expected
    folded = parts[0]
    for p in parts[1:]:  # a left fold of pairs
        folded = rpt.merge_partials([folded, p])
    assert rpt.partial_bytes(folded) == expected
    assert rpt.partial_bytes(rpt.merge_files(sorted((build / "report_parts").glob("*.arrow")), batch=2)) == expected


def test_partial_of_all_sources_at_once_equals_the_merge(build: Path):
    episodes = pq.read_table(build / layout.EPISODES).to_pylist()
    views = {}
    for f in sorted((build / "video").glob("*/views.json")):
        views.update(json.loads(f.read_text())["episodes"])
    whole = rpt.source_partial(build, episodes, views, _min_s(build))
    assert len(whole.files) > len(episodes)  # what it read, for freshness; a merge keeps none
    assert rpt.partial_bytes(replace(whole, files=())) == rpt.partial_bytes(rpt.merge_partials(_parts(build)))


def test_candidates_are_the_smallest_hashes_of_every_sample(build: Path):
    """Per dataset, the fan keeps the FAN_CANDIDATES samples of smallest seeded hash, the frames
    the FRAME_CANDIDATES of those with a frame, JPEG bytes equal to the frame file's."""
    merged = rpt.merge_partials(_parts(build))
    for role, seed, n in (("fan", rpt.FAN_SEED, rpt.FAN_CANDIDATES), ("frame", rpt.FRAME_SEED, rpt.FRAME_CANDIDATES)):
        expected: dict[int, list] = {}
        for f in sorted((build / "samples").glob("*.parquet")):
            t = pq.read_table(f, columns=["dataset_id", "tick"])
            ticks = t["tick"].to_numpy()
            if role == "frame":
                framed = set(pq.read_table(build / "frames" / f.name, columns=["tick"])["tick"].to_pylist())
                ticks = np.array([x for x in ticks if x in framed], np.int64)
            for h, tick in zip(rpt.tick_hashes(seed, f.stem, ticks), ticks):
                expected.setdefault(int(t["dataset_id"][0].as_py()), []).append((int(h), f.stem, int(tick)))
        got = rpt.candidates(merged, role)
        for d, rows in expected.items():
            mine = got.filter(got["dataset_id"] == d)
            assert list(zip(mine["hash"], mine["episode_id"], mine["tick"])) == sorted(rows)[:n]
    frames = rpt.candidates(merged, "frame")
    for e, tick, jpeg in frames.select("episode_id", "tick", "jpeg").iter_rows():
        stored = pq.read_table(build / "frames" / f"{e}.parquet", filters=[("tick", "==", tick)], columns=["jpeg"])
        assert stored["jpeg"][0].as_py() == jpeg


# --- the report's numbers against the files ------------------------------------------------------


def _timelines(root: Path) -> dict[int, dict[str, np.ndarray]]:
    """Per dataset id: the valid ticks' speeds and every framed tick's |offset| in ms (numpy)."""
    dataset_of = {e["episode_id"]: e["dataset_id"] for e in pq.read_table(root / layout.EPISODES).to_pylist()}
    out: dict[int, dict[str, list]] = {}
    for f in sorted((root / "timeline").glob("*.parquet")):
        t = pq.read_table(f)
        valid, framed = t["valid"].to_numpy(zero_copy_only=False), t["frame_index"].to_numpy() >= 0
        d = out.setdefault(dataset_of[f.stem], {"speed": [], "offset_ms": []})
        d["speed"].append(t["v_mps"].to_numpy().astype(np.float64)[valid])
        d["offset_ms"].append(np.abs(t["frame_offset_ns"].to_numpy()[framed]).astype(np.float64) / 1e6)
    return {k: {q: np.concatenate(v) for q, v in d.items()} for k, d in out.items()}


def test_the_builds_report_equals_the_files_exactly_and_quantiles_within_the_bound(build: Path):
    summary = json.loads((build / "report/summary.json").read_text())
    ticks = _timelines(build)
    motion, sync = summary["sections"]["motion"], summary["sections"]["sync"]
    spec = HISTOGRAMS["speed_mps"]
    hist = {}
    for row in (build / "report/motion-hist_speed_mps.csv").read_text().splitlines()[1:]:
        dataset, b, _, _, count, _ = row.split(",")
        hist.setdefault(dataset, np.zeros(spec.n, np.int64))[int(b)] = int(count)
    for d, v in ticks.items():
        idx = np.clip(np.floor((v["speed"] - spec.lo) / spec.width), 0, spec.n - 1).astype(int)
        assert (hist[NAME[d]] == np.bincount(idx, minlength=spec.n)).all()  # exact counts
        stats = next(r for r in motion["stats"] if r["dataset"] == NAME[d] and r["quantity"] == "speed_mps")
        assert stats["n"] == len(v["speed"]) and stats["max"] == float(v["speed"].max())
        assert abs(stats["mean"] - v["speed"].mean()) <= 5e-7 + 1e-12  # micro-unit sums
        behaviour = next(r for r in motion["behaviour"] if r["dataset"] == NAME[d])
        assert behaviour["stopped_tick_share"] == (np.abs(v["speed"]) < STOP_SPEED_MPS).mean()
        q = next(r for r in sync["frame_offset_ms"] if r["dataset"] == NAME[d])
        s = np.sort(v["offset_ms"])
        assert q["n"] == len(s) and q["max"] == s[-1]
        for key, p in (("p50", 0.5), ("p90", 0.9), ("p99", 0.99)):
            exact = s[int(np.floor(p * (len(s) - 1)))]
            assert abs(q[key] - exact) <= rpt.SKETCH_WIDTHS["frame_offset_ms"] / 2 + 1e-9, (key, q[key], exact)
    assert sync["quantile_error_bound"] == {k: w / 2 for k, w in rpt.SKETCH_WIDTHS.items()}
    frames = {f.stem: pq.read_metadata(f).num_rows for f in (build / "frames").glob("*.parquet")}
    by_dataset = {r["dataset"]: r["frames"] for r in summary["sections"]["volume"]["by_dataset"]}
    for d in ticks:
        eps = [e for e in pq.read_table(build / layout.EPISODES).to_pylist() if e["dataset_id"] == d]
        assert by_dataset[NAME[d]] == sum(frames.get(e["episode_id"], 0) for e in eps)


def test_standalone_report_equals_the_builds_and_computes_missing_partials(build: Path, tmp_path: Path):
    """``fleetdata report BUILD`` reads the partials the build wrote; without one (or with one no
    longer matching its files) it computes that source's partial on the fly: the same bytes."""
    manifest = json.loads((build / "manifest.json").read_text())
    expected = (build / "report/summary.json").read_bytes(), (build / "report/index.html").read_bytes()
    copy = tmp_path / "copy"
    shutil.copytree(build, copy, ignore=shutil.ignore_patterns("report"))
    first, second = sorted((copy / "report_parts").glob("*.arrow"))[:2]
    first.unlink()
    second.write_bytes(b"not a partial")
    build_report(copy, tmp_path / "b", manifest=manifest, registry=packaged_registry())
    assert ((tmp_path / "b/summary.json").read_bytes(), (tmp_path / "b/index.html").read_bytes()) == expected


def _report_files(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((root / "report").iterdir())}


def test_fleetdata_report_writes_the_builds_bytes_and_validate_still_passes(build: Path, tmp_path: Path, monkeypatch):
    """build, then ``fleetdata report``, then ``fleetdata validate``: the same files, byte for
    byte (version fields filled in both), and a clean validate; a report that does differ (newer
    report code, here its version) is recorded in the manifest and the report task's marker."""
    copy = tmp_path / "b"
    shutil.copytree(build, copy)
    built = _report_files(copy)
    meta = json.loads(built["summary.json"])["build"]
    assert meta["fleetdata"] and meta["schema_version"] is not None
    assert main(["report", str(copy)]) == 0
    assert _report_files(copy) == built
    assert main(["validate", str(copy)]) == 0
    monkeypatch.setattr(report_stage, "STAGE_VERSION", "newer")
    assert main(["report", str(copy)]) == 0
    assert json.loads((copy / "report/summary.json").read_text())["report_version"] == "newer"
    assert validate_build(copy) == []


def test_report_json_into_a_closed_pipe_exits_without_a_traceback(build: Path, tmp_path: Path):
    """``fleetdata report --json | head -c 10``: the reader is gone before the JSON is written."""
    copy = tmp_path / "b"
    shutil.copytree(build, copy)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleetdata", "report", "--json", str(copy)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # before the report is done: its write meets a closed pipe
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 1
    assert "Traceback" not in err and "BrokenPipe" not in err, err


# --- object stores ------------------------------------------------------------------------------


def test_on_an_object_store_the_report_task_fetches_no_timeline_sample_or_frame(build: Path, monkeypatch):
    """The report task of the build, re-run against a copy of the build in an fsspec memory store:
    what its workspace fetched (Store.get_files, observed) holds the partials and small tables
    only, and the report it writes equals the local build's."""
    root = "memory://report-partials/b"
    fs = fsspec.filesystem("memory")
    for f in build.rglob("*"):
        if f.is_file() and not f.relative_to(build).as_posix().startswith(("report/", ".tasks/")):
            fs.pipe(f"{root}/{f.relative_to(build).as_posix()}", f.read_bytes())
    markers = {
        p.parent.name: json.loads(p.read_text())
        for p in (build / ".tasks").glob("*/*.json")
        if p.parent.name == "report"
    }
    report = markers["report"]
    by_key = {}
    for p in (build / ".tasks").glob("*/*.json"):
        m = json.loads(p.read_text())
        by_key[m["key"]] = TaskResult(m["key"], m["stage"], m["label"], True, True, m["artefacts"], m["payload"])
    upstream = [by_key[k] for k in report["deps"]]
    reads = [r for r in by_key.values() if r.stage == "normalize"]
    manifest = json.loads((build / "manifest.json").read_text())
    stage = STAGES["report"]
    task = Task(
        "report",
        stage.version,
        "report",
        st.report_task,
        (packaged_registry(),),
        {"build": {k: manifest[k] for k in ("build", "product", "schema_version", "code", "until", "params")}},
        deps=tuple(report["deps"]),
        tolerates_failed_upstream=True,
        content_keyed=True,
        reads=tuple(r.key for r in reads),
        fetch_kinds=stage.fetch_kinds,
    )
    fetched: list[str] = []
    original = Store.get_files

    def recording(self, rels, local_root):
        fetched.extend(rels)
        return original(self, rels, local_root)

    monkeypatch.setattr(Store, "get_files", recording)
    result = execute(task, root, upstream, reads)
    assert result.ok, result.error
    assert any(p.startswith("report_parts/") for p in fetched)
    heavy = ("timeline/", "frames/", "samples/", "labels/", layout.ANCHOR_ASSIGNMENT, "parquet/", "wds/")
    assert not [p for p in fetched if p.startswith(heavy)]
    assert fs.cat(f"{root}/report/summary.json") == (build / "report/summary.json").read_bytes()
    fs.rm(root, recursive=True)


def test_every_product_runs_report_parts_beside_the_anchors():
    from fleetdata.dags.graph import PRODUCTS

    for product in PRODUCTS.values():
        stages = list(product.stages)
        # Before the anchors: a stage after a reduction it does not use would wait for it.
        assert stages.index("samples") < stages.index("report_parts") < stages.index("anchors")
    assert "report_parts" in STAGES["report"].after
    assert not {"ingest", "video", "samples"} & set(STAGES["report"].reads + STAGES["report"].after)
    assert not {"frames", "timeline", "samples", "anchor_assignment"} & set(STAGES["report"].fetch_kinds)


@pytest.mark.parametrize("n", [1, 2, 7])
def test_sketch_quantiles_are_within_half_a_bin(n: int):
    rng = np.random.default_rng(n)
    values_ns = rng.integers(0, 40_000_000, size=n * 101)
    bins = values_ns // rpt.FRAME_OFFSET_SKETCH_NS
    sketch = rpt._sketch(bins)
    v = np.sort(values_ns / 1e6)
    for q in (0.0, 0.5, 0.9, 0.99, 1.0):
        est = rpt.quantile_from_sketch(*sketch, rpt.SKETCH_WIDTHS["frame_offset_ms"], q, v[0], v[-1])
        assert abs(est - v[int(np.floor(q * (len(v) - 1)))]) <= rpt.SKETCH_WIDTHS["frame_offset_ms"] / 2 + 1e-9


def test_hashes_are_stable_and_seeded():
    h = rpt.tick_hashes(19, "abc", np.arange(5))
    assert h.dtype == np.uint64 and len(set(h.tolist())) == 5
    assert (h == rpt.tick_hashes(19, "abc", np.arange(5))).all()
    assert not (h == rpt.tick_hashes(20, "abc", np.arange(5))).any()
    # pinned: a report's picks must not move with numpy or the platform
    assert h[:3].tolist() == [2737604098205630094, 8575796695680560670, 9297232189800306845]
