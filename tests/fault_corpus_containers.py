"""Fault corpus, containers area (issue #29): MCAP files whose summary is missing or damaged, MCAP
chunks that do not read, messages with an absurd receive time, empty messages.

Every fault goes into an existing group folder (``bad_fleet/<robot>/``, ``bad_jackal/``), names
prefixed ``containers_``. :func:`write_faults` returns the faults; :func:`expected_kept` says, per
fault, how many messages of the video and odometry topics a reader must still give (the intact
segment's counts less those of the damaged chunk), which tests/pipeline/logs/test_containers_hostile.py checks.
"""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import breakup_chunk

from fleetdata.pipeline.sample_data.writers import write_chunk_crcs
from tests.fault_corpus import F_ODOM, F_VIDEO, J_ODOM, JACKAL, Fault, rewrite_mcap, rewrite_raw_ros1
from tests.faults import rewrite_ros1

YEARS_40_NS = 40 * 365 * 86400 * 1_000_000_000


def fleet_segment(sample_dir: Path) -> Path:
    return sorted((sample_dir / "fleet").glob("*/*"))[0]


def _mcap(seg: Path) -> Path:
    return next(seg.glob("*.mcap"))


def chunk_indexes(mcap: Path) -> list:
    with mcap.open("rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def chunk_topics(mcap: Path, index) -> list[str]:
    """The topic of every message in one chunk of an intact file, in stored order."""
    with mcap.open("rb") as f:
        topics = {c.id: c.topic for c in make_reader(f).get_summary().channels.values()}
        f.seek(index.chunk_start_offset + 9)
        records = breakup_chunk(Chunk.read(ReadDataStream(f)))
    return [topics[r.channel_id] for r in records if hasattr(r, "log_time")]


def _summary_start(mcap: Path) -> int:
    data = mcap.read_bytes()
    return struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]


def _edit(src: Path, dst: Path, change) -> None:
    """A copy of the rosbag2 directory ``src`` at ``dst`` whose .mcap bytes are ``change(bytearray)``."""
    shutil.copytree(src, dst)
    mcap = _mcap(dst)
    data = bytearray(mcap.read_bytes())
    mcap.write_bytes(bytes(change(data)))
    mcap.rename(dst / f"{dst.name}.mcap")  # rosbag2 names the file after its directory
    meta = dst / "metadata.yaml"
    if meta.exists():
        meta.write_text(meta.read_text().replace(f"{src.name}.mcap", f"{dst.name}.mcap"))


def _fleet(sample_dir: Path, root: Path) -> list[Fault]:
    seg = fleet_segment(sample_dir)
    robot = seg.parent.name
    d = root / "bad_fleet" / robot
    d.mkdir(parents=True, exist_ok=True)
    src = _mcap(seg)
    summary_at = _summary_start(src)
    chunks = chunk_indexes(src)
    c1, c2 = chunks[1], chunks[2]
    last = chunks[-1]
    data_end = last.chunk_start_offset + last.chunk_length + last.message_index_length

    def no_summary(b: bytearray) -> bytearray:  # the data section and its data-end record only
        return b[:summary_at]

    def killed(b: bytearray) -> bytearray:  # after the last chunk and its indexes: nothing more
        return b[:data_end]

    def garbled_summary(b: bytearray) -> bytearray:
        n = len(b) - 8 - 29 - summary_at
        b[summary_at : summary_at + n] = bytes((k * 131 + 7) % 251 for k in range(n))
        return b

    def summary_offset(b: bytearray) -> bytearray:
        struct.pack_into("<Q", b, len(b) - 8 - 20, 1 << 62)
        return b

    def summary_length(b: bytearray) -> bytearray:  # the first summary record claims 2**60 bytes
        struct.pack_into("<Q", b, summary_at + 1, 1 << 60)
        return b

    def chunk_crc(b: bytearray) -> bytearray:
        at = c1.chunk_start_offset + 9 + 24
        struct.pack_into("<I", b, at, struct.unpack_from("<I", b, at)[0] ^ 0x5A5A5A5A)
        return b

    def chunk_garbage(b: bytearray) -> bytearray:  # the compressed bytes of a chunk, overwritten
        mid = c2.chunk_start_offset + c2.chunk_length // 3
        b[mid : mid + 256] = bytes((k * 37 + 11) % 256 for k in range(256))
        return b

    def chunk_length(b: bytearray) -> bytearray:  # a chunk record claims far more than the file
        struct.pack_into("<Q", b, c1.chunk_start_offset + 1, 1 << 40)
        return b

    edits = {
        "containers_no_summary": no_summary,
        "containers_killed_recorder": killed,
        "containers_garbled_summary": garbled_summary,
        "containers_summary_offset": summary_offset,
        "containers_summary_length": summary_length,
        "containers_chunk_crc": chunk_crc,
        "containers_chunk_garbage": chunk_garbage,
        "containers_chunk_length": chunk_length,
    }
    for name, change in edits.items():
        _edit(seg, d / name, change)
    (d / "containers_killed_recorder" / "metadata.yaml").unlink()  # older recorders write it last
    bare = d / "containers_bare_no_summary.mcap"
    bare.write_bytes(src.read_bytes()[:summary_at])

    def absurd_recv(topic, i, recv, msg):  # header stamp fine, receive time 40 years ahead
        return [(recv + YEARS_40_NS if topic == F_ODOM and i == 60 else recv, msg)]

    def empty_odom(topic, i, recv, msg):
        return [(recv, b"" if topic == F_ODOM and i == 70 else msg)]

    for name, edit in (("containers_absurd_recv", absurd_recv), ("containers_empty_odom", empty_odom)):
        rewrite_mcap(seg, d / name, edit)
        write_chunk_crcs(_mcap(d / name))
    names = [*edits, "containers_bare_no_summary.mcap"]
    faults = [Fault(f"bad_fleet/{robot}/{n}", "unreadable") for n in names]
    return faults + [
        Fault(f"bad_fleet/{robot}/containers_absurd_recv", "absurd_stamp"),
        Fault(f"bad_fleet/{robot}/containers_empty_odom", "undecodable_message"),
    ]


def _jackal(sample_dir: Path, root: Path) -> list[Fault]:
    d = root / "bad_jackal"
    d.mkdir(parents=True, exist_ok=True)
    src = sample_dir / JACKAL
    seen: dict[str, int] = {}

    def absurd_recv(topic, recv, msg):
        seen[topic] = seen.get(topic, -1) + 1
        return [(recv + YEARS_40_NS if topic == J_ODOM and seen[topic] == 40 else recv, msg)]

    rewrite_ros1(src, d / "containers_absurd_recv.bag", absurd_recv)
    count = {"n": -1}

    def empty_odom(topic, recv, raw):
        if topic == J_ODOM:
            count["n"] += 1
            if count["n"] == 30:
                return b""
        return raw

    rewrite_raw_ros1(src, d / "containers_empty_odom.bag", empty_odom)
    return [
        Fault("bad_jackal/containers_absurd_recv.bag", "absurd_stamp"),
        Fault("bad_jackal/containers_empty_odom.bag", "undecodable_message"),
    ]


def expected_kept(sample_dir: Path, name: str) -> dict[str, int]:
    """Messages of the video and odometry topics a read of fault ``name`` (a fleet one) must give:
    the intact segment's counts (from its summary) less those of the chunk the fault destroys."""
    src = _mcap(fleet_segment(sample_dir))
    with src.open("rb") as f:
        summary = make_reader(f).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[cid] for cid, c in summary.channels.items()}
    kept = {F_VIDEO: counts[F_VIDEO], F_ODOM: counts[F_ODOM]}
    chunks = chunk_indexes(src)
    lost = {
        "containers_chunk_crc": chunks[1],
        "containers_chunk_length": chunks[1],
        "containers_chunk_garbage": chunks[2],
    }
    if name in lost:
        topics = chunk_topics(src, lost[name])
        kept = {t: n - topics.count(t) for t, n in kept.items()}
    return kept


def write_faults(sample_dir: Path, gnm_dir: Path, root: Path) -> list[Fault]:
    """Write this area's damaged inputs under ``root``; return their faults."""
    return _fleet(sample_dir, root) + _jackal(sample_dir, root)
