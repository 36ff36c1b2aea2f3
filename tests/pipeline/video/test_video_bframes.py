"""Reordering video (B-frames, B-pyramid, open GOP), as phones and action cameras record it.

The sample generator encodes a 6 s fleet segment with libx264 ``bframes=3``, ``b-pyramid`` and open
GOPs: one access unit per message in decode order, header stamp = presentation time. Every frame
must come out of :class:`VideoDecoder` and the video stage with its stamp, pixel-equal to FFmpeg's
own decode of the same packets; a recording cut between keyframes loses only the frames presented
before its first keyframe (``no_keyframe_yet``); damage still loses its span up to the next keyframe.
H.265 (libx265, same structure) goes through the same path where this PyAV build has it.
"""

from __future__ import annotations

import dataclasses
import io
import json
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from rosbags.rosbag2 import Reader as Ros2Reader

from fleetdata.cli import main as cli_main
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, plan_logs, run_job
from fleetdata.pipeline.sample_data.messages import ros2_typestore
from fleetdata.pipeline.video.calibration import load_calibration
from fleetdata.pipeline.video.codec import VideoDecoder, plane_view
from fleetdata.pipeline.video.pictures import Decoded
from fleetdata.pipeline.video.stage import encode_jpeg, plan_layout, render_view
from fleetdata.pipeline.video.undistort import MapCache
from fleetdata.pipeline.video.view import default_view
from fleetdata.storage.atomic import write_json_atomic
from tests.pipeline.video.test_video_stage import VIDEO, Log, rewrite_video

LOG_S = 6.0
BFRAMES = 3
CUT = 15  # the cut recording starts 15 packets into the stream, mid-GOP
HEVC_MISSING = not {"libx265", "hevc"} <= set(av.codecs_available)
HEVC_REASON = "this PyAV build's FFmpeg has no libx265 encoder or no hevc decoder"


@dataclasses.dataclass(frozen=True)
class Packet:
    stamp_ns: int  # header stamp: presentation time of the picture it holds
    recv_ns: int
    data: bytes


def video_packets(log_dir: Path) -> list[Packet]:
    """The video topic's messages in file (decode) order."""
    store, out = ros2_typestore(), []
    with Ros2Reader(log_dir) as reader:
        for conn, recv, raw in reader.messages(connections=[c for c in reader.connections if c.topic == VIDEO]):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            out.append(Packet(msg.timestamp.sec * 1_000_000_000 + msg.timestamp.nanosec, recv, bytes(msg.data)))
    return out


def decode_all(packets: list[Packet], codec: str = "h264") -> list:
    """Every result of one VideoDecoder over the packets (indices = positions in the list)."""
    decoder = VideoDecoder(codec)
    results = [r for i, p in enumerate(packets) for r in decoder.send(i, p.stamp_ns, p.data)]
    return results + decoder.flush()


def ffmpeg_pictures(packets: list[Packet], codec: str = "h264") -> list[tuple[np.ndarray, ...]]:
    """FFmpeg's own decode of the concatenated Annex B packets: (Y, U, V) per picture, presentation order."""
    with av.open(io.BytesIO(b"".join(p.data for p in packets)), format=codec) as container:
        return [tuple(plane_view(pl).copy() for pl in f.planes[:3]) for f in container.decode(video=0)]


def by_stamp(packets: list[Packet], pictures: list) -> dict[int, tuple[np.ndarray, ...]]:
    """Presentation-order pictures keyed by their stamp (stamps sorted = presentation order)."""
    stamps = sorted(p.stamp_ns for p in packets)
    assert len(stamps) == len(pictures)
    return dict(zip(stamps, pictures))


def keyframe_indices(packets: list[Packet], codec: str = "h264") -> list[int]:
    """Packet indices whose picture FFmpeg flags as a keyframe (IDR, recovery point, CRA)."""
    ctx = av.CodecContext.create(codec, "r")
    keys = []
    for i, p in enumerate(packets + [None]):
        packet = None if p is None else av.Packet(p.data)
        if packet is not None:
            packet.pts = i
        try:
            keys += [int(f.pts) for f in ctx.decode(packet) if f.key_frame]
        except av.InvalidDataError:
            pass  # a packet before the first keyframe (no parameter sets yet)
    return sorted(keys)


def assert_pixels(results: list, reference: dict[int, tuple[np.ndarray, ...]]) -> None:
    for r in results:
        assert isinstance(r, Decoded) and r.layout == "yuv420"
        for got, want in zip(r.planes, reference[r.stamp_ns]):
            np.testing.assert_array_equal(got, want)


@pytest.fixture(scope="module")
def bframe_log(tmp_path_factory) -> Log:
    """A 6 s fleet segment, 320x180, encoded with B-frames (pyramid, open GOP) by the generator."""
    out = tmp_path_factory.mktemp("bframe_logs")
    (out / "truth").mkdir()
    (out / "calibration").mkdir()
    jobs = plan_logs(SampleDataConfig(out=out, seed=5, minutes=0.1, width=320, height=180, h264_bframes=BFRAMES))
    job = next(j for j in jobs if j.spec.dataset == "fleet")
    job = dataclasses.replace(job, spec=dataclasses.replace(job.spec, duration_s=LOG_S))
    cal = out / "calibration" / f"{job.spec.robot_instance}.json"
    write_json_atomic(job.calibration, cal)
    threads = cv2.getNumThreads()
    run_job(str(out), job, 90, h264_bframes=BFRAMES)
    cv2.setNumThreads(threads)  # rendering sets OpenCV to one thread for the whole process
    return Log(out / job.path, "fleet", job.spec.robot_instance, cal)


@pytest.fixture(scope="module")
def packets(bframe_log) -> list[Packet]:
    return video_packets(bframe_log.path)


@pytest.fixture(scope="module")
def reference(packets) -> dict[int, tuple[np.ndarray, ...]]:
    return by_stamp(packets, ffmpeg_pictures(packets))


def stage_jpegs(
    log: Log, path: Path, out: Path, pictures: dict[int, tuple[np.ndarray, ...]], codec: str = "h264"
) -> tuple:
    """Run ingest + the video stage on ``path``; returns (result, episode, rows, expected JPEG by
    source stamp), the expectation rendered from ``pictures`` through the same view."""
    episodes = log.ingest(path)
    calibration = load_calibration(log.calibration)
    view = default_view(calibration.camera)
    result = log.video(out, episodes, path=path, view=view)
    ((ep_id, timeline),) = episodes
    rows = pq.read_table(result.paths[ep_id]).to_pylist()
    decoded = {r.stamp_ns: r for r in decode_all(video_packets(path), codec) if isinstance(r, Decoded)}
    some = next(iter(decoded.values()))
    plan = MapCache().plan(calibration, view, some.size, plan_layout("yuv420"))
    want = {s: encode_jpeg(render_view(plan, dataclasses.replace(decoded[s], planes=pictures[s])), 90) for s in decoded}
    return result, timeline, rows, want


def test_generator_writes_b_frames_in_decode_order_with_presentation_stamps(bframe_log, packets):
    truth = json.loads((bframe_log.path.parent.parent.parent / "truth" / f"{bframe_log.path.name}.json").read_text())
    stamps = np.array([p.stamp_ns for p in packets])
    recv = np.array([p.recv_ns for p in packets])
    assert sorted(stamps.tolist()) == truth["camera"]["stamp_ns"], "one message per frame, true capture stamps"
    assert (np.diff(stamps) < 0).sum() > len(packets) // 4, "decode order differs from presentation order"
    assert (np.diff(recv) >= 0).all() and (recv > stamps).all(), "received in order, after capture"
    keys = keyframe_indices(packets)
    idr = [
        i
        for i, p in enumerate(packets)
        if any(p.data[k + 3] & 0x1F == 5 for k in range(len(p.data) - 3) if p.data[k : k + 3] == b"\x00\x00\x01")
    ]
    assert len(keys) >= 3 and idr == [0], "later GOPs are open: recovery-point I-frames, not IDR"
    decoder = VideoDecoder("h264")
    for i, p in enumerate(packets):
        decoder.send(i, p.stamp_ns, p.data)
    assert decoder.ctx.reorder_depth >= 2, "a B-pyramid: the decoder holds more than one picture"


def test_every_b_frame_decodes_in_index_order_pixel_equal_to_ffmpeg(packets, reference):
    results = decode_all(packets)
    assert [r.index for r in results] == list(range(len(packets)))
    assert [r.stamp_ns for r in results] == [p.stamp_ns for p in packets]
    assert_pixels(results, reference)


def test_video_stage_gives_every_tick_its_frame(bframe_log, reference, tmp_path: Path):
    result, timeline, rows, want = stage_jpegs(bframe_log, bframe_log.path, tmp_path, reference)
    assert result.problems == [] and result.quarantine.num_rows == 0
    fi = timeline.column("frame_index").to_numpy()
    assert [r["tick"] for r in rows] == timeline.column("tick").to_numpy()[fi >= 0].tolist()
    assert all(r["jpeg"] == want[r["t_ns"] + r["frame_offset_ns"]] for r in rows)


def test_recording_cut_between_keyframes_loses_only_the_frames_before_its_first_keyframe(
    bframe_log, packets, reference, tmp_path: Path
):
    cut = packets[CUT:]
    first_key = keyframe_indices(cut)[0]
    before = {i for i, p in enumerate(cut) if p.stamp_ns < cut[first_key].stamp_ns}
    assert max(before) > first_key, "the open GOP's leading B-frames are among them"
    results = decode_all(cut)
    assert [r.index for r in results] == list(range(len(cut)))
    assert {r.index for r in results if not isinstance(r, Decoded)} == before
    assert {r.reason for r in results if not isinstance(r, Decoded)} == {"no_keyframe_yet"}
    assert_pixels([r for r in results if isinstance(r, Decoded)], reference)

    late = tmp_path / "late_seg"
    rewrite_video(bframe_log.path, late, lambda i, msg: None if i < CUT else msg)
    result, timeline, rows, want = stage_jpegs(bframe_log, late, tmp_path / "out", reference)
    # One problem for the ticks' span, and one per run of consecutive indices no tick uses.
    assert {p.reason for p in result.problems} == {"no_keyframe_yet"}
    assert "first keyframe" in result.problems[0].detail
    fi = timeline.column("frame_index").to_numpy()
    lost = set(timeline.column("tick").to_numpy()[np.isin(fi, sorted(before))].tolist())
    assert lost and {r["tick"] for r in rows} == set(timeline.column("tick").to_numpy()[fi >= 0].tolist()) - lost
    assert all(r["jpeg"] == want[r["t_ns"] + r["frame_offset_ns"]] for r in rows)


@pytest.mark.parametrize("damage", ["truncated", "dropped"])
def test_damage_loses_its_span_to_the_next_keyframe_and_its_leading_frames(packets, reference, damage: str):
    keys = keyframe_indices(packets)
    bad, nxt = keys[1] - 9, keys[1]  # mid-GOP, and the next keyframe
    span = {i for i in range(bad, nxt)} | {
        i for i in range(nxt, len(packets)) if packets[i].stamp_ns < packets[nxt].stamp_ns
    }
    decoder = VideoDecoder("h264")
    results = []
    for i, p in enumerate(packets):
        if i == bad and damage == "dropped":
            results += decoder.skip(i, p.stamp_ns, f"frame {i}: message does not deserialise")
        else:
            results += decoder.send(i, p.stamp_ns, p.data[: len(p.data) // 3] if i == bad else p.data)
    results += decoder.flush()
    assert [r.index for r in results] == list(range(len(packets)))
    failed = [r for r in results if not isinstance(r, Decoded)]
    assert {r.index for r in failed} == span and {r.reason for r in failed} == {"corrupt_frame"}
    assert_pixels([r for r in results if isinstance(r, Decoded)], reference)


def test_sample_data_cli_writes_b_frame_video(tmp_path: Path):
    out = tmp_path / "sample"
    assert (
        cli_main(
            [
                "sample-data",
                str(out),
                "--only",
                "fleet",
                "--minutes",
                "0.1",
                "--width",
                "160",
                "--height",
                "90",
                "--h264-bframes",
                "2",
                "--workers",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    log = next(x for x in json.loads((out / "manifest.json").read_text())["logs"])
    packets = video_packets(out / log["path"])
    stamps = [p.stamp_ns for p in packets]
    assert sorted(stamps) == json.loads((out / log["truth"]["meta"]).read_text())["camera"]["stamp_ns"]
    assert stamps != sorted(stamps)
    results = decode_all(packets)
    assert all(isinstance(r, Decoded) for r in results) and len(results) == len(packets)


def hevc_packets(packets: list[Packet], reference: dict[int, tuple[np.ndarray, ...]]) -> list[Packet]:
    """The same pictures through libx265 (bframes=3, B-pyramid, open GOP), one packet per access
    unit in decode order, each stamped with its picture's presentation time and received as the
    H.264 message at its position was."""
    enc = av.CodecContext.create("libx265", "w")
    (y, _, _) = next(iter(reference.values()))
    enc.width, enc.height, enc.pix_fmt = y.shape[1], y.shape[0], "yuv420p"
    enc.time_base, enc.framerate = Fraction(1, 20), Fraction(20, 1)
    enc.options = {
        "preset": "veryfast",
        "x265-params": "keyint=40:min-keyint=40:scenecut=0:bframes=3:b-adapt=0:"
        "b-pyramid=1:open-gop=1:repeat-headers=1:frame-threads=1:pools=none:log-level=error",
    }
    stamps = sorted(reference)
    out = []
    for i, s in enumerate(stamps + [None]):
        frame = None
        if s is not None:
            yuv = np.concatenate([plane.ravel() for plane in reference[s]]).reshape(-1, enc.width)
            frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
            frame.pts = i
        out += [(stamps[p.pts], bytes(p)) for p in enc.encode(frame)]
    assert len(out) == len(packets)
    return [Packet(s, p.recv_ns, data) for (s, data), p in zip(out, packets)]


@pytest.fixture(scope="module")
def hevc(packets, reference) -> list[Packet]:
    if HEVC_MISSING:
        pytest.skip(HEVC_REASON)
    return hevc_packets(packets, reference)


def test_h265_with_b_frames_decodes_every_frame(bframe_log, hevc, tmp_path: Path):
    assert [p.stamp_ns for p in hevc] != sorted(p.stamp_ns for p in hevc)
    hevc_reference = by_stamp(hevc, ffmpeg_pictures(hevc, "hevc"))
    results = decode_all(hevc, "hevc")
    assert [r.index for r in results] == list(range(len(hevc)))
    assert_pixels(results, hevc_reference)

    def to_h265(i, msg):
        sec, nanosec = divmod(hevc[i].stamp_ns, 1_000_000_000)
        return dataclasses.replace(
            msg,
            format="h265",
            data=np.frombuffer(hevc[i].data, np.uint8),
            timestamp=dataclasses.replace(msg.timestamp, sec=sec, nanosec=nanosec),
        )

    h265_log = tmp_path / "h265_seg"
    rewrite_video(bframe_log.path, h265_log, to_h265)
    result, timeline, rows, want = stage_jpegs(bframe_log, h265_log, tmp_path / "out", hevc_reference, "hevc")
    assert result.problems == [] and len(rows) == (timeline.column("frame_index").to_numpy() >= 0).sum()
    assert all(r["jpeg"] == want[r["t_ns"] + r["frame_offset_ns"]] for r in rows)


def test_h265_cut_between_keyframes_loses_only_the_frames_before_its_first_keyframe(hevc):
    hevc_reference = by_stamp(hevc, ffmpeg_pictures(hevc, "hevc"))
    cut = hevc[CUT:]
    first_key = keyframe_indices(cut, "hevc")[0]
    before = {i for i, p in enumerate(cut) if p.stamp_ns < cut[first_key].stamp_ns}
    assert max(before) > first_key, "the CRA's leading (RASL) pictures are among them"
    results = decode_all(cut, "hevc")
    assert [r.index for r in results] == list(range(len(cut)))
    assert {r.index for r in results if not isinstance(r, Decoded)} == before
    assert {r.reason for r in results if not isinstance(r, Decoded)} == {"no_keyframe_yet"}
    assert_pixels([r for r in results if isinstance(r, Decoded)], hevc_reference)
