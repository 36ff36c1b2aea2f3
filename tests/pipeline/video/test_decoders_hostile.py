"""Hostile image payloads (issue #29): every decoder refuses a declared size beyond the pixel limit
before allocating, turns any decoder error into ``corrupt_frame`` for that frame, treats an empty
message as one bad message, and a video stream resumes at the next keyframe after any damage."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.rosbag2 import Reader as Ros2Reader

from fleetdata.pipeline.logs import open_log
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, generate
from fleetdata.pipeline.sample_data.messages import ros2_typestore
from fleetdata.pipeline.video.codec import VideoDecoder
from fleetdata.pipeline.video.decode import decode_still, iter_frames
from fleetdata.pipeline.video.pictures import Decoded, Failure
from fleetdata.pipeline.video.raw_image import decode_raw
from fleetdata.schemas.registry import load_datasets
from tests import fault_corpus_decoders as corpus
from tests.fault_corpus import F_VIDEO, J_IMAGE, JACKAL, build_reasons, corpus_sources
from tests.faults import keyframe_messages
from tests.repo_packages import REPO


@pytest.fixture(scope="module")
def gnm_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gnm")
    generate(SampleDataConfig(out=out, seed=4, minutes=0.34, width=320, height=180, datasets=("gnm",)), progress=False)
    return out


@pytest.fixture(scope="module")
def segment(sample_dir: Path) -> Path:
    return sorted((sample_dir / "fleet").glob("*/*"))[0]


@pytest.fixture(scope="module")
def packets(segment: Path) -> list[bytes]:
    """The fleet segment's H.264 access units, in file order."""
    store = ros2_typestore()
    with Ros2Reader(segment) as reader:
        conns = [c for c in reader.connections if c.topic == F_VIDEO]
        return [bytes(store.deserialize_cdr(raw, c.msgtype).data) for c, _, raw in reader.messages(connections=conns)]


def _decode_all(packets: list[bytes], decoder: VideoDecoder | None = None) -> dict[int, Decoded | Failure]:
    """index -> result; a Decoded's planes are hashed at once (they are views into the decoder's frame)."""
    decoder = decoder or VideoDecoder("h264")
    out: dict[int, Decoded | Failure] = {}
    for i, p in enumerate(packets):
        out.update((r.index, r) for r in decoder.send(i, i * 50_000_000, p))
    out.update((r.index, r) for r in decoder.flush())
    return out


def _digest(r: Decoded | Failure) -> str:
    if isinstance(r, Failure):
        return r.reason
    return hashlib.sha256(b"".join(np.ascontiguousarray(p).tobytes() for p in r.planes)).hexdigest()


# ------------------------------------------------------------------------------ still images and raw


def _small_jpeg() -> bytes:
    import cv2

    return cv2.imencode(".jpg", np.full((16, 24, 3), 128, np.uint8))[1].tobytes()


@pytest.mark.parametrize(
    "name, data, words",
    [
        ("jpeg bomb", corpus.jpeg_with_size(_small_jpeg(), 60000, 60000), "declares 60000x60000"),
        ("jpeg 0x0", corpus.jpeg_with_size(_small_jpeg(), 0, 0), "does not decode cleanly"),
        ("png bomb", corpus.png_bomb(60000, 60000), "declares 60000x60000"),
        ("png without IHDR", corpus.png_without_ihdr(), "IHDR"),
        ("empty", b"", "empty image message"),
        ("SOI+EOI only", b"\xff\xd8\xff\xd9", "does not decode cleanly"),
    ],
)
def test_hostile_still_is_one_corrupt_frame(name, data, words):
    out = decode_still(7, 1, data)
    assert isinstance(out, Failure) and out.reason == "corrupt_frame" and out.index == 7, name
    assert words in out.cause, out.cause


def test_any_decoder_exception_is_a_corrupt_frame():
    # With the pixel check lifted, OpenCV itself raises cv2.error (its own 2^30-pixel guard): that
    # unusual exception type is still this frame's corrupt_frame, not a failed task.
    out = decode_still(0, 0, corpus.png_bomb(60000, 60000), max_pixels=10**12)
    assert isinstance(out, Failure) and out.reason == "corrupt_frame" and "error" in out.cause
    # numpy 2 raises OverflowError for a raw payload of values beyond uint8 (a RawPixels of ints)
    msg = SimpleNamespace(encoding="mono8", width=2, height=2, step=2, is_bigendian=0, data=[300, 1, 2, 3])
    out = decode_raw(0, 0, msg)
    assert isinstance(out, Failure) and out.reason == "corrupt_frame" and "OverflowError" in out.cause


@pytest.mark.parametrize(
    "fields, words",
    [
        (dict(width=60000, height=60000, step=180000), "needs"),  # far beyond the data
        (dict(step=0xFFFFFFFF), "needs"),
        (dict(width=0, height=0, step=0, data=b""), "needs"),
    ],
)
def test_hostile_raw_image_is_one_corrupt_frame(fields, words):
    msg = SimpleNamespace(
        **{"encoding": "bgr8", "width": 4, "height": 3, "step": 12, "is_bigendian": 0, "data": bytes(36), **fields}
    )
    out = decode_raw(0, 0, msg)
    assert isinstance(out, Failure) and out.reason == "corrupt_frame" and words in out.cause, out


def test_raw_image_over_the_pixel_limit_is_refused_before_converting():
    msg = SimpleNamespace(encoding="bayer_rggb8", width=400, height=300, step=400, is_bigendian=0, data=bytes(120000))
    assert isinstance(decode_raw(0, 0, msg), Decoded)
    out = decode_raw(0, 0, msg, max_pixels=400 * 300 - 1)
    assert isinstance(out, Failure) and out.reason == "corrupt_frame" and "declares 400x300" in out.cause


def test_pixel_limit_applies_to_every_frame_of_a_jpeg_log(sample_dir: Path):
    ds = load_datasets()["scand_jackal"]
    with open_log(sample_dir / JACKAL, JACKAL, ds) as log:
        wanted = np.arange(20)
        kept = list(iter_frames(log, J_IMAGE, wanted))
        w, h = kept[0].size
        refused = list(iter_frames(log, J_IMAGE, wanted, max_pixels=w * h - 1))
    assert all(isinstance(f, Decoded) and f.size == (w, h) for f in kept)
    assert [f.reason for f in refused] == ["corrupt_frame"] * 20 and f"declares {w}x{h}" in refused[0].cause


# ------------------------------------------------------------------------------ video


def test_empty_video_message_costs_only_its_gop(packets: list[bytes], segment: Path):
    k = keyframe_messages(segment, F_VIDEO)
    healthy = _decode_all(packets)
    bad = k[1] + 5
    damaged = _decode_all([b"" if i == bad else p for i, p in enumerate(packets)])
    assert sorted(damaged) == list(range(len(packets)))
    lost = [i for i, r in damaged.items() if isinstance(r, Failure)]
    assert lost == list(range(bad, k[2]))  # the empty message and its GOP's later frames, nothing else
    assert {damaged[i].reason for i in lost} == {"corrupt_frame"} and "empty video message" in damaged[bad].cause
    kept = sum(isinstance(r, Decoded) for r in damaged.values())
    assert kept == len(packets) - (k[2] - bad)
    # every frame outside the damage is the healthy stream's, pixel for pixel
    assert all(_digest(damaged[i]) == _digest(healthy[i]) for i in damaged if i not in lost)


def test_empty_messages_at_every_keyframe_cost_only_their_gops(packets: list[bytes], segment: Path):
    k = keyframe_messages(segment, F_VIDEO)
    hit = set(k[1::2])  # every other keyframe empty
    damaged = _decode_all([b"" if i in hit else p for i, p in enumerate(packets)])
    gops = list(zip(k, k[1:] + [len(packets)]))
    for lo, hi in gops:
        verdicts = {isinstance(damaged[i], Decoded) for i in range(lo, hi)}
        assert verdicts == ({False} if lo in hit else {True}), (lo, hi)


def test_drained_decoder_is_replaced_and_resumes_at_the_next_keyframe(packets: list[bytes], segment: Path):
    """A decoder that reached end of stream (libavcodec's EOF state: it takes no more packets)
    mid-stream, as an empty packet used to put it in, is replaced by a fresh one."""
    k = keyframe_messages(segment, F_VIDEO)
    decoder = VideoDecoder("h264")
    out: dict[int, Decoded | Failure] = {}
    for i, p in enumerate(packets):
        if i == k[1] + 3:
            decoder.ctx.decode(None)  # drain: every later send raises av.EOFError
        out.update((r.index, r.reason if isinstance(r, Failure) else "ok") for r in decoder.send(i, i, p))
    out.update((r.index, r.reason if isinstance(r, Failure) else "ok") for r in decoder.flush())
    assert all(out[i] == "ok" for i in range(k[2], len(packets)))
    assert {out[i] for i in range(k[1] + 3, k[2])} == {"corrupt_frame"}


def test_sps_bomb_costs_its_gop_and_resumes(packets: list[bytes], segment: Path):
    k = keyframe_messages(segment, F_VIDEO)
    started = time.perf_counter()
    out = _decode_all([corpus.with_sps_size(p, 1000, 1000) if k[1] <= i < k[2] else p for i, p in enumerate(packets)])
    seconds = time.perf_counter() - started
    assert [i for i, r in out.items() if isinstance(r, Failure)] == list(range(k[1], k[2]))
    assert {r.reason for r in out.values() if isinstance(r, Failure)} == {"corrupt_frame"}
    assert seconds < 10, seconds  # unlimited, libavcodec conceals 16000x16000 pictures for ~40 s


def test_stream_whose_every_keyframe_is_too_large_is_corrupt_not_unkeyed(packets: list[bytes]):
    """A refused first keyframe is damage (corrupt_frame), not a stream that starts mid-GOP."""
    out = _decode_all(packets[:80], VideoDecoder("h264", max_pixels=320 * 180 - 1))
    assert {r.reason for r in out.values() if isinstance(r, Failure)} == {"corrupt_frame"} and len(out) == 80
    same = _decode_all(packets[:80], VideoDecoder("h264", max_pixels=320 * 180))
    assert all(isinstance(r, Decoded) for r in same.values())


_MEMORY_PROBE = """
import json, resource
import numpy as np
from types import SimpleNamespace
from fleetdata.pipeline.video.codec import VideoDecoder
from fleetdata.pipeline.video.decode import decode_still
from fleetdata.pipeline.video.raw_image import decode_raw
from tests import fault_corpus_decoders as corpus
import cv2
packets = [bytes.fromhex(h) for h in json.load(open({packets!r}))]
jpeg = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
before = rss_mb()
results = [
    decode_still(0, 0, corpus.jpeg_with_size(jpeg, 60000, 60000)),
    decode_still(0, 0, corpus.png_bomb(60000, 60000)),
    decode_raw(0, 0, SimpleNamespace(encoding="bgr8", width=60000, height=60000, step=180000, is_bigendian=0,
                                     data=jpeg)),
]
decoder = VideoDecoder("h264")
for i, p in enumerate(packets):
    results += decoder.send(i, i, corpus.with_sps_size(p, 1000, 1000))
results += decoder.flush()
print(json.dumps({{"grown_mb": rss_mb() - before, "reasons": sorted({{r.reason for r in results}})}}))
"""


def test_bombs_do_not_allocate(packets: list[bytes], tmp_path: Path):
    """JPEG, PNG, raw and H.264 bombs in a fresh process: peak RSS grows by less than 64 MB
    (before the limit: the JPEG bomb took 10 GB, the H.264 one 1.3 GB)."""
    root = REPO
    (tmp_path / "packets.json").write_text(json.dumps([p.hex() for p in packets[:40]]))
    code = _MEMORY_PROBE.format(packets=str(tmp_path / "packets.json"))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"\nbombs: peak RSS grew {result['grown_mb']:.1f} MB")
    assert result["reasons"] == ["corrupt_frame"] and result["grown_mb"] < 64, result


# ------------------------------------------------------------------------------ one build


@pytest.mark.slow  # one build of 15 damaged logs: ~1.5 min of CPU
def test_decoder_faults_cost_only_themselves(sample_dir: Path, gnm_dir: Path, tmp_path: Path, tiny_build):
    """The decoder faults beside one healthy Jackal bag in one build: each its reason, no failed
    task, the build validates, and the healthy bag keeps every frame."""
    root = tmp_path / "root"
    faults = corpus.write_faults(sample_dir, gnm_dir, root)
    shutil.copytree(sample_dir / "calibration", root / "calibration")
    (root / "scand").mkdir()
    shutil.copyfile(sample_dir / JACKAL, root / JACKAL)
    groups = {"bad_jackal/*", "bad_fleet/*/*", "bad_gnm/*"}
    sources = [s for s in corpus_sources(root) if s["glob"] in groups]
    sources.append({**sources[0], "glob": JACKAL})
    _, _, by_source = build_reasons(tiny_build, "decoders", sources)
    wrong = {f.path: sorted(by_source.get(f.path, ())) for f in faults if f.reason not in by_source.get(f.path, ())}
    assert not wrong, wrong
    assert JACKAL not in by_source
    assert len(faults) >= 8
