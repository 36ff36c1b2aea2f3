"""Containers under hostile damage (issue #29): an MCAP without a summary or with a damaged one
keeps every message; a corrupt chunk costs only its own messages (counted against the intact
segment's summary counts); messages come in file order, so one absurd receive time costs only its
message; an empty message is one bad message. The faults are tests/fault_corpus_containers.py's."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleetdata.pipeline.ingest.read_log import read_raw_log
from fleetdata.pipeline.logs import LogError, open_log
from fleetdata.pipeline.logs.messages import BadMsg
from fleetdata.schemas.registry import load_datasets
from tests.fault_corpus import F_ODOM, F_VIDEO, J_ODOM
from tests.fault_corpus_containers import YEARS_40_NS, expected_kept, fleet_segment, write_faults


def want_lost(sample_dir: Path, name: str) -> int:
    return expected_kept(sample_dir, "healthy")[F_ODOM] - expected_kept(sample_dir, name)[F_ODOM]


DATASETS = load_datasets()


@pytest.fixture(scope="module")
def corpus(sample_dir: Path, tmp_path_factory) -> tuple[Path, list]:
    root = tmp_path_factory.mktemp("containers_corpus")
    return root, write_faults(sample_dir, sample_dir, root)


def _dataset(source: str) -> str:
    return "fleet" if source.startswith("bad_fleet/") else "scand_jackal"


def _ingest(root: Path, fault) -> tuple[list[str], object]:
    """(the reasons of its rows, the RawLog or None): what the ingest stage files for it."""
    try:
        raw = read_raw_log(root / fault.path, DATASETS[_dataset(fault.path)], fault.path, "robot", "")
    except LogError as err:
        return [err.reason], None
    return [p.reason for p in raw.problems], raw


def test_each_fault_gets_its_reason_and_the_healthy_log_none(corpus, sample_dir: Path):
    root, faults = corpus
    assert len(faults) >= 13
    seg = fleet_segment(sample_dir)
    healthy = read_raw_log(seg, DATASETS["fleet"], seg.name, "robot", "")
    assert healthy.problems == []
    for fault in faults:  # an exception other than LogError here would be a task_failed
        reasons, _ = _ingest(root, fault)
        assert fault.reason in reasons, (fault, reasons)


@pytest.mark.parametrize(
    "name",
    [
        "containers_no_summary",
        "containers_killed_recorder",
        "containers_garbled_summary",
        "containers_summary_offset",
        "containers_summary_length",
        "containers_bare_no_summary.mcap",
        "containers_chunk_crc",
        "containers_chunk_garbage",
        "containers_chunk_length",
    ],
)
def test_every_message_outside_the_damage_is_kept(corpus, sample_dir: Path, name: str):
    root, faults = corpus
    (fault,) = [f for f in faults if f.path.endswith("/" + name)]
    reasons, raw = _ingest(root, fault)
    want = expected_kept(sample_dir, name)
    assert raw is not None and set(reasons) == {"unreadable"}, reasons
    assert len(raw.frames.index) == want[F_VIDEO] and len(raw.odom.x_m) == want[F_ODOM]
    if "chunk" in name:  # the lost chunk is one row, naming the file, its offset and what it held
        lost = [p for p in raw.problems if " bytes " in p.detail]
        assert len(lost) == 1 and "read on from byte" in lost[0].detail and "containers_chunk_" in lost[0].detail
        if name != "containers_chunk_length":  # its message indexes are past a length that is garbage
            assert f"{want_lost(sample_dir, name)} message(s) of /odom" in lost[0].detail


def test_healthy_counts_are_the_generator_counts(sample_dir: Path):
    seg = fleet_segment(sample_dir)
    raw = read_raw_log(seg, DATASETS["fleet"], seg.name, "robot", "")
    want = expected_kept(sample_dir, "healthy")
    assert len(raw.frames.index) == want[F_VIDEO] and len(raw.odom.x_m) == want[F_ODOM]


@pytest.mark.parametrize(
    ("path", "topic", "k"),
    [("bad_fleet/{robot}/containers_absurd_recv", F_ODOM, 60), ("bad_jackal/containers_absurd_recv.bag", J_ODOM, 40)],
)
def test_an_absurd_receive_time_stays_where_it_was_recorded(corpus, sample_dir: Path, path, topic, k):
    root, _ = corpus
    path = path.format(robot=fleet_segment(sample_dir).parent.name)
    ds = DATASETS[_dataset(path)]
    with open_log(root / path, path, ds) as log:
        poses = [r for _, r in log.read({"odom": topic})]
    recv = [p.recv_ns for p in poses]
    assert recv[k] - recv[k - 1] > YEARS_40_NS // 2  # in file order, not sorted to the end
    assert all(a <= b for a, b in zip(recv[: k - 1], recv[1:k], strict=True)) and recv[k + 1] < recv[k]
    reasons, raw = _ingest(root, type("F", (), {"path": path})())
    assert reasons == ["absurd_stamp"] and len(raw.odom.x_m) == len(poses) - 1


@pytest.mark.parametrize(
    ("path", "topic", "k"),
    [("bad_fleet/{robot}/containers_empty_odom", F_ODOM, 70), ("bad_jackal/containers_empty_odom.bag", J_ODOM, 30)],
)
def test_an_empty_message_is_one_bad_message(corpus, sample_dir: Path, path, topic, k):
    root, _ = corpus
    path = path.format(robot=fleet_segment(sample_dir).parent.name)
    with open_log(root / path, path, DATASETS[_dataset(path)]) as log:
        records = [r for _, r in log.read({"odom": topic})]
    (bad,) = [r for r in records if isinstance(r, BadMsg)]
    assert bad.index == k and "empty" in bad.cause
