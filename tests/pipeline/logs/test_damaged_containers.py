"""Damaged containers: a ROS 1 bag cut short or with a damaged index is read chunk by chunk up to
the damage (pipeline/logs/ros1_chunks.py); a fleet MCAP chunk whose bytes changed fails its CRC
instead of decoding into wrong messages, and costs only itself."""

from __future__ import annotations

import re
import shutil
import struct
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import breakup_chunk
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import ReaderError
from rosbags.rosbag1 import Writer as Ros1Writer

from fleetdata.pipeline.ingest.read_log import read_raw_log
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.logs import LogError, open_log
from fleetdata.pipeline.logs.ros1_chunks import Ros1ChunksLog
from fleetdata.pipeline.sample_data.messages import ros1_typestore
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
JACKAL = "scand/jackal_000.bag"
IMAGE = "/camera/rgb/image_raw/compressed"
ODOM = "/jackal_velocity_controller/odom"


def _raw(path: Path, dataset: str = "scand_jackal"):
    return read_raw_log(path, DATASETS[dataset], path.name, "robot", "")


def _streams(raw) -> dict[str, list[tuple]]:
    """Per-topic records, exact: frame (stamp, index), odometry (stamp, x, y, yaw)."""
    o = raw.odom
    return {
        "frames": list(zip(raw.frames.stamp_ns.tolist(), raw.frames.index.tolist())),
        "odom": list(zip(o.stamp_ns.tolist(), o.x_m.tolist(), o.y_m.tolist(), o.yaw_rad.tolist())),
    }


def _is_prefix(part: dict[str, list], whole: dict[str, list]) -> bool:
    return all(part[k] == whole[k][: len(part[k])] for k in whole)


def _complete_chunk_counts(bag: Path, cut: int) -> dict[str, int]:
    """Messages per topic in the chunks of ``bag`` that lie wholly before byte ``cut``."""
    with Ros1Reader(bag) as reader:
        topic = {c.id: c.topic for c in reader.connections}
        counts = dict.fromkeys(topic.values(), 0)
        for info in reader.chunk_infos:
            chunk = reader.chunks[info.pos]
            if chunk.datapos + chunk.datasize <= cut:
                for cid, n in info.connection_counts.items():
                    counts[topic[cid]] += n
    return counts


def _index_pos(bag: Path) -> int:
    data = bag.read_bytes()
    at = data.index(b"index_pos=") + len(b"index_pos=")
    return struct.unpack("<Q", data[at : at + 8])[0]


def _cut(src: Path, dst: Path, fraction: float) -> int:
    data = src.read_bytes()
    cut = int(len(data) * fraction)
    dst.write_bytes(data[:cut])
    return cut


def _damage_offset(detail: str) -> int:
    found = re.search(r"damaged from byte (\d+)", detail)
    assert found, detail
    return int(found.group(1))


@pytest.fixture(scope="module")
def intact(sample_dir: Path):
    bag = sample_dir / JACKAL
    return bag, _streams(_raw(bag))


@pytest.mark.parametrize("fraction", [0.9, 0.5])
def test_a_truncated_bag_keeps_every_whole_chunk_and_record_before_the_cut(intact, tmp_path: Path, fraction: float):
    bag, whole = intact
    cut_bag = tmp_path / f"cut_{int(fraction * 100)}.bag"
    cut = _cut(bag, cut_bag, fraction)
    raw = _raw(cut_bag)
    got = _streams(raw)
    assert _is_prefix(got, whole)
    complete = _complete_chunk_counts(bag, cut)
    assert len(got["frames"]) >= complete[IMAGE] and len(got["odom"]) >= complete[ODOM]
    assert 0 < len(got["frames"]) < len(whole["frames"]) and 0 < len(got["odom"]) < len(whole["odom"])
    (problem,) = raw.problems
    assert problem.reason == "unreadable" and cut_bag.name in problem.detail
    offset = _damage_offset(problem.detail)
    assert cut - 200_000 < offset <= cut  # the last whole record ends where the damage starts

    ref = SourceRef(
        cut_bag,
        f"broken/{cut_bag.name}",
        "scand_jackal",
        "jackal-01",
        bag.parent.parent / "calibration" / "jackal-01.json",
    )
    result = ingest_log(ref, DATASETS, EMBODIMENTS)
    assert result.episodes.num_rows >= 1
    rows = result.quarantine.to_pylist()
    assert [r["reason"] for r in rows] == ["unreadable"]
    assert f"broken/{cut_bag.name}" in rows[0]["detail"] and f"byte {offset}" in rows[0]["detail"]


def test_a_bag_with_its_index_zeroed_reads_whole(intact, tmp_path: Path):
    bag, whole = intact
    data = bytearray(bag.read_bytes())
    at = _index_pos(bag)
    data[at:] = bytes(len(data) - at)
    broken = tmp_path / "zeroed_index.bag"
    broken.write_bytes(bytes(data))
    with pytest.raises(ReaderError):  # rosbags alone refuses it
        with Ros1Reader(broken):
            pass
    with open_log(broken, broken.name, DATASETS["scand_jackal"]) as log:
        assert isinstance(log, Ros1ChunksLog) and set(log.topics) == {IMAGE, ODOM}
    raw = _raw(broken)
    assert _streams(raw) == whole
    (problem,) = raw.problems
    assert problem.reason == "unreadable" and _damage_offset(problem.detail) == at


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_a_compressed_bag_keeps_exactly_its_whole_chunks(intact, tmp_path: Path, compression: str):
    bag, whole = intact
    packed = tmp_path / f"{compression}.bag"
    store = ros1_typestore()
    writer = Ros1Writer(packed)
    writer.set_compression(Ros1Writer.CompressionFormat[compression.upper()])
    writer.chunk_threshold = 256 * 1024  # several chunks in a short log
    with Ros1Reader(bag) as reader, writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        for c, recv, raw in reader.messages():
            writer.write(conns[c.id], recv, raw)
    cut_bag = tmp_path / f"{compression}_cut.bag"
    cut = _cut(packed, cut_bag, 0.9)
    complete = _complete_chunk_counts(packed, cut)
    assert complete[IMAGE] > 0
    raw = _raw(cut_bag)
    got = _streams(raw)
    assert _is_prefix(got, whole)
    assert (len(got["frames"]), len(got["odom"])) == (complete[IMAGE], complete[ODOM])
    (problem,) = raw.problems
    assert problem.reason == "unreadable" and compression in problem.detail


def test_a_bag_with_no_readable_chunk_is_unreadable(intact, tmp_path: Path):
    bag, _ = intact
    stub = tmp_path / "stub.bag"
    stub.write_bytes(bag.read_bytes()[:4200])  # the bag header and the start of the first chunk
    with pytest.raises(LogError, match="stub.bag") as err:
        open_log(stub, "x/stub.bag", DATASETS["scand_jackal"])
    assert err.value.reason == "unreadable" and "read from the start" in err.value.detail


def test_the_video_stage_on_a_truncated_bag_gives_the_frames_before_the_cut(intact, sample_dir: Path, tmp_path: Path):
    bag, _ = intact
    cal = sample_dir / "calibration" / "jackal-01.json"
    ref = SourceRef(bag, bag.name, "scand_jackal", "jackal-01", cal)
    episodes = sorted(ingest_log(ref, DATASETS, EMBODIMENTS).timelines.items())
    cut_bag = tmp_path / "cut.bag"
    _cut(bag, cut_bag, 0.5)
    ds = DATASETS["scand_jackal"]
    clean = undistort_log(bag, ds, episodes, cal, None, tmp_path / "clean")
    broken = undistort_log(cut_bag, ds, episodes, cal, None, tmp_path / "broken")
    rows = {ep: pq.read_table(p).to_pylist() for ep, p in broken.paths.items()}
    clean_rows = {ep: pq.read_table(p).to_pylist() for ep, p in clean.paths.items()}
    kept = 0
    for ep, ep_rows in clean_rows.items():
        got = rows[ep]
        assert got == ep_rows[: len(got)]
        kept += len(got)
    assert 0 < kept < sum(len(r) for r in clean_rows.values())
    assert broken.problems and all(p.reason == "unreadable" and "cut.bag" in p.detail for p in broken.problems)


def _fleet_segment(sample_dir: Path) -> Path:
    return sorted((sample_dir / "fleet").glob("*/*"))[0]


def test_fleet_mcap_chunks_carry_crcs(sample_dir: Path):
    seg = _fleet_segment(sample_dir)
    mcap = seg / f"{seg.name}.mcap"
    with mcap.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        indexes = reader.get_summary().chunk_indexes
        crcs = []
        for index in indexes:
            f.seek(index.chunk_start_offset + 9)
            crcs.append(Chunk.read(ReadDataStream(f)).uncompressed_crc)
        assert len(crcs) >= 2 and all(crcs)
        assert sum(1 for _ in reader.iter_messages()) > 0  # every chunk passes its check


@pytest.mark.parametrize("bare", [False, True])
def test_a_flipped_byte_in_a_fleet_mcap_chunk_is_detected(sample_dir: Path, tmp_path: Path, bare: bool):
    seg = _fleet_segment(sample_dir)
    whole = _streams(_raw(seg, "fleet"))
    copy = tmp_path / seg.name
    shutil.copytree(seg, copy)
    mcap = copy / f"{seg.name}.mcap"
    with mcap.open("rb") as f:
        second = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    data = bytearray(mcap.read_bytes())
    data[second.chunk_start_offset + second.chunk_length // 2] ^= 0x40  # inside some message's bytes
    mcap.write_bytes(bytes(data))
    raw = _raw(mcap if bare else copy, "fleet")
    got = _streams(raw)
    # Only that chunk is lost: every frame and pose outside it is kept, in order (frames counted by
    # stamp: the indices after the chunk count the frames read).
    with (seg / f"{seg.name}.mcap").open("rb") as f:
        topics = {c.id: c.topic for c in make_reader(f).get_summary().channels.values()}
        f.seek(second.chunk_start_offset + 9)
        in_chunk = [
            topics[r.channel_id] for r in breakup_chunk(Chunk.read(ReadDataStream(f))) if hasattr(r, "log_time")
        ]
    lost_frames, lost_poses = in_chunk.count("/camera/front/h264"), in_chunk.count("/odom")
    assert lost_frames and lost_poses
    assert len(got["frames"]) == len(whole["frames"]) - lost_frames
    assert len(got["odom"]) == len(whole["odom"]) - lost_poses
    assert set(got["odom"]) <= set(whole["odom"]) and got["odom"][-1] == whole["odom"][-1]
    assert {s for s, _ in got["frames"]} <= {s for s, _ in whole["frames"]}
    (problem,) = raw.problems
    assert problem.reason == "unreadable" and "checksum" in problem.detail and seg.name in problem.detail
    assert (
        f"bytes {second.chunk_start_offset}.." in problem.detail
        and f"{lost_poses} message(s) of /odom" in problem.detail
    )


def test_a_bag_left_by_a_killed_recorder_reads_up_to_the_cut(intact, tmp_path: Path):
    """rosbag's recorder writes a chunk header with its sizes 0 and fills them in when the chunk
    closes, and the index only at the end: killed, it leaves index_pos 0, an open chunk whose
    records follow its header, and a cut tail."""
    bag, whole = intact
    data = bytearray(bag.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at : at + 8] = bytes(8)
    with Ros1Reader(bag) as reader:
        last = reader.chunks[reader.chunk_infos[-1].pos]
    data[last.datapos - 4 : last.datapos] = bytes(4)  # the open chunk's data length
    killed = tmp_path / "killed.bag"
    killed.write_bytes(bytes(data[: int(len(data) * 0.9)]))
    raw = _raw(killed)
    got = _streams(raw)
    assert _is_prefix(got, whole) and len(got["frames"]) > _complete_chunk_counts(bag, last.datapos)[IMAGE]
    (problem,) = raw.problems
    assert problem.reason == "unreadable" and "not indexed" in problem.detail
