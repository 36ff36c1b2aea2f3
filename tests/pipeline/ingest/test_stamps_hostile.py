"""Absurd message times, invalid GPS fixes and one spelling of a source (issue #29, "stamps").

- Each kind of tests/fault_corpus_stamps.py, ingested: its reason, one message (or fix) fewer on
  exactly the stream that was changed (counted against the healthy log's streams), and the same
  episodes and ticks as the healthy log (a bad time costs only itself: no split, no lost span).
- The window rule of pipeline.ingest.read_log (median +- max(24 h, 2 IQR); negative is absurd) and
  the GPS rule (status >= 0 fixes only) on synthetic streams, at their edges.
- A build (slow) over the healthy logs and the kinds: each reason, no task_failed, validate passes,
  and every quarantine row's source is one of the spec's source identities.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.dags.stages import failed_task_rows
from fleetdata.dags.tasks import TaskResult
from fleetdata.pipeline.ingest.read_log import ABSURD_MARGIN_NS, NS, read_raw_log, screen_gps, screen_stamps
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef
from tests.builds import source
from tests.fault_corpus import JACKAL, Fault, build_reasons
from tests.fault_corpus_stamps import F_GPS, write_faults

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
T0 = 1_780_000_000 * NS
TOPICS = {"image": "/img", "odom": "/odom", "gps": "/gps", "control_mode": "/mode"}
# which raw stream each kind changes (the others must keep every message)
STREAM = {"odom": "odom", "image": "frames", "video": "frames", "gps": "gps", "control": "control"}


@pytest.fixture(scope="module")
def corpus(sample_dir: Path, tmp_path_factory) -> tuple[Path, list[Fault]]:
    root = tmp_path_factory.mktemp("stamps")
    shutil.copytree(sample_dir / "calibration", root / "calibration")
    return root, write_faults(sample_dir, sample_dir, root)


def _fleet_seg(sample_dir: Path) -> Path:
    return sorted((sample_dir / "fleet").glob("*/*"))[0]


def _ref(path: Path, source: str, cal_dir: Path) -> SourceRef:
    fleet = "bad_fleet/" in source or source.startswith("fleet/")
    robot = Path(source).parent.name if fleet else "jackal-01"
    return SourceRef(path, source, "fleet" if fleet else "scand_jackal", robot, cal_dir / f"{robot}.json")


def _counts(path: Path, source: str) -> dict[str, int]:
    ds = DATASETS["fleet" if "fleet" in source else "scand_jackal"]
    raw = read_raw_log(path, ds, source, "robot", "")
    streams = {"odom": raw.odom, "frames": raw.frames, "gps": raw.gps, "control": raw.control}
    return {k: len(s.stamp_ns) for k, s in streams.items() if s is not None}


def test_each_kind_costs_one_message_and_gets_its_reason(corpus, sample_dir: Path):
    root, faults = corpus
    cal = sample_dir / "calibration"
    healthy = {}
    for src in (JACKAL, str(_fleet_seg(sample_dir).relative_to(sample_dir))):
        result = ingest_log(_ref(sample_dir / src, src, cal), DATASETS, EMBODIMENTS)
        assert result.quarantine.num_rows == 0
        healthy["fleet" if "fleet" in src else "jackal"] = (
            _counts(sample_dir / src, src),
            result.episodes.column("n_ticks").to_pylist(),
        )
    assert {"gps", "control"} <= set(healthy["fleet"][0])  # the fleet kinds have these streams to change
    checked = 0
    for f in faults:
        result = ingest_log(_ref(root / f.path, f.path, cal), DATASETS, EMBODIMENTS)
        rows = result.quarantine.to_pylist()
        assert [r["reason"] for r in rows] == [f.reason], (f.path, rows)
        assert all(r["source"] == f.path and r["detail"].startswith(f.path) for r in rows)
        if f.reason == "unreadable":
            continue
        counts, ticks = healthy["fleet" if "fleet" in f.path else "jackal"]
        changed = STREAM[f.path.rsplit("/", 1)[1].split("_")[1]]
        expected = {k: n - (k == changed) for k, n in counts.items()}
        assert _counts(root / f.path, f.path) == expected, f.path
        assert ("1 message(s)" if f.reason == "absurd_stamp" else "1 fix(es)") in rows[0]["detail"]
        assert result.episodes.column("n_ticks").to_pylist() == ticks, f.path
        checked += 1
    assert checked >= 14


def _cols(image_ns, odom_ns, recv_offset_ns=5_000_000, heads=True) -> dict[str, list]:
    def rows(ts, extra):
        return [(int(t) if heads else 0, int(t) + recv_offset_ns, *extra) for t in ts]

    return {
        "image": rows(image_ns, (0,)),
        "odom": rows(odom_ns, (0.0, 0.0, 0.0, 0.0, 0.0)),
        "gps": [],
        "control_mode": [],
    }


def test_the_window_is_the_median_plus_a_day_or_two_interquartile_ranges():
    t = T0 + np.arange(400) * 50_000_000  # a 20 s log
    cols = _cols(t, np.concatenate([t, [t[200] + ABSURD_MARGIN_NS + 60 * NS, t[100] + ABSURD_MARGIN_NS - 60 * NS]]))
    problems = screen_stamps(cols, TOPICS, "header", "log")
    assert [(p.reason, "1 message(s) of /odom" in p.detail) for p in problems] == [("absurd_stamp", True)]
    assert len(cols["odom"]) == 401 and len(cols["image"]) == 400  # 23 h ahead is a clock jump, not absurd

    long = T0 + np.linspace(0, 30 * 3600 * NS, 2000).astype(np.int64)  # a 30 h log: kept whole (IQR term)
    cols = _cols(long, long)
    assert screen_stamps(cols, TOPICS, "header", "log") == [] and len(cols["odom"]) == 2000

    cols = _cols(t, np.concatenate([t, [-5 * NS]]))  # before 1970 (a ROS1 stamp after 2038 read as int32)
    assert [p.reason for p in screen_stamps(cols, TOPICS, "header", "log")] == ["absurd_stamp"]
    assert len(cols["odom"]) == 400


def test_the_receive_clock_ignores_header_stamps_and_a_zero_header_is_none():
    t = T0 + np.arange(400) * 50_000_000
    cols = _cols(t, t)
    cols["image"][7] = (1 * NS, cols["image"][7][1], 0)  # a header in 1970: unused on the receive clock
    cols["odom"][9] = (0, cols["odom"][9][1], *cols["odom"][9][2:])  # no header: timed by receive time
    assert screen_stamps(cols, TOPICS, "receive", "log") == []
    assert [p.detail.split(" skipped")[0] for p in screen_stamps(cols, TOPICS, "header", "log")] == [
        "log: 1 message(s) of /img"
    ]
    cols = _cols(t, t)
    cols["odom"][9] = (cols["odom"][9][0], 3 * NS, *cols["odom"][9][2:])  # a receive time in 1970, header fine
    assert [p.detail.split(" skipped")[0] for p in screen_stamps(cols, TOPICS, "header", "log")] == [
        "log: 1 message(s) of /odom"
    ]


def test_gps_fixes_outside_the_globe_or_not_finite_are_dropped_and_no_fix_messages_are_kept():
    rows = [
        (T0, T0, 90.0, -180.0, 0),  # the edges are valid
        (T0 + 1, T0 + 1, 90.000001, 10.0, 0),
        (T0 + 2, T0 + 2, 10.0, 180.5, 2),
        (T0 + 3, T0 + 3, float("nan"), 10.0, 1),
        (T0 + 4, T0 + 4, 10.0, float("-inf"), 0),
        (T0 + 5, T0 + 5, float("nan"), float("nan"), -1),  # no fix: NaN is what a receiver sends
        (T0 + 6, T0 + 6, 37.7, -122.4, 0),
    ]
    cols = {"gps": list(rows)}
    (problem,) = screen_gps(cols, {"gps": F_GPS}, "header", "log")
    assert problem.reason == "bad_gps_fix" and "4 fix(es)" in problem.detail
    assert (problem.t_start_ns, problem.t_end_ns) == (T0 + 1, T0 + 4)
    assert cols["gps"] == [rows[0], rows[5], rows[6]]


def test_a_failed_per_source_task_names_its_source_as_the_stages_do():
    failed = [
        TaskResult("k1", "video", "fleet:fleet/fleet-017/seg0", False, False, [], {}, "boom"),
        TaskResult("k2", "anchors", "pretrain", False, False, [], {}, "boom"),
    ]
    rows = failed_task_rows(failed, DATASETS)
    assert [r["source"] for r in rows] == ["fleet/fleet-017/seg0", "pretrain"]
    assert rows[0]["detail"].startswith("fleet:fleet/fleet-017/seg0: boom")


@pytest.mark.slow
def test_a_build_gives_each_kind_its_reason_and_every_row_one_spelling_of_its_source(
    corpus, sample_dir: Path, tiny_build
):
    root, faults = corpus
    seg = _fleet_seg(sample_dir)
    for rel, src in ((JACKAL, sample_dir / JACKAL), (str(seg.relative_to(sample_dir)), seg)):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        if not (root / rel).exists():
            (shutil.copytree if src.is_dir() else shutil.copyfile)(src, root / rel)
    sources = [
        source("scand_jackal", root, glob="scand/*.bag"),
        source("scand_jackal", root, glob="bad_jackal/*"),
        source("fleet", root, glob="fleet/*/*"),
        source("fleet", root, glob="bad_fleet/*/*"),
    ]
    out, rows, by_source = build_reasons(tiny_build, "stamps", sources)
    assert {f.path: f.reason for f in faults if f.reason not in by_source.get(f.path, set())} == {}
    identities = {JACKAL, str(seg.relative_to(sample_dir))} | {f.path for f in faults}
    assert {r["source"] for r in rows} <= identities
    stages = {(r["stage"], r["source"]) for r in rows}
    fleet = f"bad_fleet/{seg.parent.name}"
    empty, control = f"{fleet}/stamps_empty_segment", f"{fleet}/stamps_control_1970"
    # the preferences stage: a log without episodes, and a control-mode message in 1970 (no phantom takeover)
    assert {("ingest", empty), ("preferences", empty), ("preferences", control)} <= stages
    episodes = pq.read_table(out / "episodes.parquet").column("source").to_pylist()
    assert set(episodes) == identities - {empty}  # every other kind keeps its episode
