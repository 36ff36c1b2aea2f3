"""Raw ``sensor_msgs/Image`` decoding in every supported encoding, against ground truth made here.

Unit tests: a known BGR picture (a smooth gradient with distinct R, G, B; odd width and height;
padded rows with junk in the padding) is encoded into each encoding by numpy code in this file,
independent of the decoder, then decoded and compared: exactly where the encoding is lossless,
within PSNR / colour tolerances for Bayer demosaicing and 4:2:2 chroma subsampling. Solid colour
patches pin the Bayer pattern -> OpenCV code mapping and the 4:2:2 byte orders.

Stage test: a sample SCAND Jackal bag re-published as raw images in each encoding goes through the
ingest and video stages and gives frames close to the JPEG path's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, plan_logs, run_job
from fleetdata.pipeline.sample_data.messages import ros1_typestore
from fleetdata.pipeline.video.pictures import Decoded, Failure
from fleetdata.pipeline.video.raw_image import RAW_ENCODINGS, decode_raw
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.atomic import write_json_atomic
from tests.builds import ALL_TRAIN_K8, source

W, H, PAD = 37, 23, 5  # odd sizes; rows padded by PAD junk bytes
JUNK = 0xA5
BGR_INDEX = {"b": 0, "g": 1, "r": 2}
BAYER = ("rggb", "bggr", "gbrg", "grbg")
YUV422 = {"yuv422": "uyvy", "uyvy": "uyvy", "yuv422_yuy2": "yuyv", "yuyv": "yuyv"}
RED, GREEN, BLUE = (0, 0, 255), (0, 255, 0), (255, 0, 0)


def gradient(w: int = W, h: int = H) -> np.ndarray:
    """(h, w, 3) uint8 BGR: R rises left to right, G top to bottom, B falls along the diagonal."""
    x, y = np.meshgrid(np.linspace(0.0, 1.0, w), np.linspace(0.0, 1.0, h))
    r, g, b = 30 + 200 * x, 20 + 210 * y, 235 - 100 * x - 110 * y
    return np.round(np.stack([b, g, r], axis=-1)).astype(np.uint8)


def patches(w: int = 33, h: int = 11) -> np.ndarray:
    """(h, w, 3) uint8 BGR: three solid blocks side by side, red | green | blue (w // 3 wide each)."""
    out = np.zeros((h, w, 3), np.uint8)
    third = w // 3
    for k, colour in enumerate((RED, GREEN, BLUE)):
        out[:, k * third : (k + 1) * third if k < 2 else w] = colour
    return out


def patch_centres(w: int = 33, h: int = 11) -> list[tuple[int, int]]:
    """(row, col) of each block's centre in :func:`patches`."""
    third = w // 3
    return [(h // 2, third // 2), (h // 2, third + third // 2), (h // 2, w - third // 2)]


def mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """(h, w) Bayer mosaic; ``pattern`` names the top-left 2x2 block row by row (ROS naming)."""
    out = np.empty(bgr.shape[:2], np.uint8)
    for k, colour in enumerate(pattern):
        dy, dx = divmod(k, 2)
        out[dy::2, dx::2] = bgr[dy::2, dx::2, BGR_INDEX[colour]]
    return out


def to_yuv422(bgr: np.ndarray, order: str) -> np.ndarray:
    """(h, 2w) uint8 4:2:2 bytes, BT.601 limited range, one chroma sample (the pair's mean) per
    horizontal pixel pair; ``order`` "uyvy" (U Y0 V Y1) or "yuyv" (Y0 U Y1 V)."""
    b, g, r = (bgr[..., i].astype(np.float64) for i in range(3))
    y = 16 + (65.481 * r + 128.553 * g + 24.966 * b) / 255
    cb = 128 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255
    cr = 128 + (112.0 * r - 93.786 * g - 18.214 * b) / 255
    u, v = (cb[:, 0::2] + cb[:, 1::2]) / 2, (cr[:, 0::2] + cr[:, 1::2]) / 2
    y0, y1 = y[:, 0::2], y[:, 1::2]
    quad = (u, y0, v, y1) if order == "uyvy" else (y0, u, y1, v)
    return np.round(np.stack(quad, axis=-1)).clip(0, 255).astype(np.uint8).reshape(bgr.shape[0], -1)


def mono16_values(bgr: np.ndarray, seed: int = 0) -> np.ndarray:
    """(h, w) uint16 grey: the picture's grey as the high byte, a random low byte (so the byte order matters)."""
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.uint16)
    return grey << 8 | np.random.default_rng(seed).integers(0, 256, grey.shape, dtype=np.uint16)


def encode(encoding: str, bgr: np.ndarray, big_endian: bool = False) -> np.ndarray:
    """The picture's pixels in ``encoding`` as (h, row bytes) uint8, built here with numpy."""
    h, w = bgr.shape[:2]
    alpha = np.random.default_rng(1).integers(0, 256, (h, w, 1), dtype=np.uint8)
    name = {"8uc1": "mono8", "8uc3": "bgr8", "16uc1": "mono16"}.get(encoding.lower(), encoding.lower())
    if name == "mono8":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if name == "mono16":
        return mono16_values(bgr).astype(">u2" if big_endian else "<u2").view(np.uint8).reshape(h, -1)
    if name.startswith("bayer_"):
        return mosaic(bgr, name[6:10])
    if name in YUV422:
        return to_yuv422(bgr, YUV422[name])
    channels = {
        "bgr8": bgr,
        "rgb8": bgr[..., ::-1],
        "bgra8": np.concatenate([bgr, alpha], -1),
        "rgba8": np.concatenate([bgr[..., ::-1], alpha], -1),
    }[name]
    return np.ascontiguousarray(channels).reshape(h, -1)


def message(
    encoding: str,
    rows: np.ndarray,
    width: int,
    pad: int = PAD,
    big_endian: bool = False,
    last_row_padded: bool = True,
    data_type=np.asarray,
) -> SimpleNamespace:
    """A sensor_msgs/Image-like message holding ``rows`` ((h, row bytes) uint8), each padded by ``pad`` junk bytes."""
    h, row = rows.shape
    padded = np.full((h, row + pad), JUNK, np.uint8)
    padded[:, :row] = rows
    data = padded.ravel()[: None if last_row_padded else padded.size - pad]
    return SimpleNamespace(
        encoding=encoding, width=width, height=h, step=row + pad, is_bigendian=int(big_endian), data=data_type(data)
    )


def decode(encoding: str, bgr: np.ndarray, **kw) -> Decoded:
    """Encode ``bgr`` here, decode it with the code under test; the result must be a Decoded."""
    out = decode_raw(3, 1000, message(encoding, encode(encoding, bgr, kw.get("big_endian", False)), bgr.shape[1], **kw))
    assert isinstance(out, Decoded), out
    assert (out.index, out.stamp_ns, out.size) == (3, 1000, (bgr.shape[1], bgr.shape[0]))
    return out


def as_bgr(frame: Decoded) -> np.ndarray:
    """A colour Decoded's pixels as (h, w, 3) BGR."""
    (image,) = frame.planes
    assert frame.layout in ("bgr", "rgb") and image.dtype == np.uint8
    return image[..., ::-1] if frame.layout == "rgb" else image


def test_every_encoding_in_the_table_is_tested():
    tested = {"mono8", "8UC1", "mono16", "16UC1", "rgb8", "bgr8", "8UC3", "rgba8", "bgra8"}
    assert set(RAW_ENCODINGS) == tested | {f"bayer_{p}8" for p in BAYER} | set(YUV422)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "8UC3", "rgba8", "bgra8", "RGB8"])
def test_lossless_colour_encodings_decode_exactly(encoding: str):
    bgr = gradient()
    np.testing.assert_array_equal(as_bgr(decode(encoding, bgr)), bgr)


@pytest.mark.parametrize("encoding", ["mono8", "8UC1"])
def test_mono8_decodes_exactly(encoding: str):
    bgr = gradient()
    out = decode(encoding, bgr)
    assert out.layout == "gray"
    np.testing.assert_array_equal(out.planes[0], cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


@pytest.mark.parametrize("encoding", ["mono16", "16UC1"])
@pytest.mark.parametrize("big_endian", [False, True])
def test_mono16_is_scaled_to_8_bits_by_its_high_byte(encoding: str, big_endian: bool):
    bgr = gradient()
    out = decode(encoding, bgr, big_endian=big_endian)
    assert out.layout == "gray" and out.planes[0].dtype == np.uint8
    np.testing.assert_array_equal(out.planes[0], (mono16_values(bgr) >> 8).astype(np.uint8))


@pytest.mark.parametrize("encoding", ["mono8", "8UC1", "rgb8", "bgr8", "8UC3"])
@pytest.mark.parametrize("last_row_padded", [True, False])
def test_byte_layouts_are_views_into_the_message(encoding: str, last_row_padded: bool):
    bgr = gradient()
    msg = message(encoding, encode(encoding, bgr), W, last_row_padded=last_row_padded)
    out = decode_raw(0, 0, msg)
    assert np.shares_memory(out.planes[0], msg.data)
    expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if out.layout == "gray" else bgr
    np.testing.assert_array_equal(out.planes[0] if out.layout == "gray" else as_bgr(out), expected)


def test_data_as_bytes_decodes_the_same():
    bgr = gradient()
    out = decode_raw(0, 0, message("bgr8", encode("bgr8", bgr), W, data_type=lambda a: a.tobytes()))
    np.testing.assert_array_equal(as_bgr(out), bgr)


@pytest.mark.parametrize("pattern", BAYER)
@pytest.mark.parametrize("last_row_padded", [True, False])
def test_bayer_demosaics_the_gradient(pattern: str, last_row_padded: bool):
    bgr = gradient()
    got = as_bgr(decode(f"bayer_{pattern}8", bgr, last_row_padded=last_row_padded))
    assert cv2.PSNR(got, bgr) > 40
    inner = (slice(2, -2), slice(2, -2))  # bilinear demosaicing of a linear ramp is exact inside
    assert np.abs(got[inner].astype(int) - bgr[inner]).max() <= 2


@pytest.mark.parametrize("pattern", BAYER)
def test_bayer_pattern_gives_red_green_and_blue_back(pattern: str):
    """A wrong pattern -> OpenCV code mapping swaps red and blue or turns them green."""
    got = as_bgr(decode(f"bayer_{pattern}8", patches()))
    assert [tuple(got[r, c].tolist()) for r, c in patch_centres()] == [RED, GREEN, BLUE]


@pytest.mark.parametrize("encoding", list(YUV422))
def test_yuv422_decodes_within_chroma_subsampling(encoding: str):
    bgr = gradient(w=W - 1)  # 4:2:2 needs an even width
    got = as_bgr(decode(encoding, bgr))
    assert cv2.PSNR(got, bgr) > 40
    assert np.abs(got.astype(int) - bgr).max() <= 4


@pytest.mark.parametrize("encoding", list(YUV422))
def test_yuv422_byte_order_gives_red_green_and_blue_back(encoding: str):
    got = as_bgr(decode(encoding, patches(w=34)))
    for (r, c), colour in zip(patch_centres(w=34), (RED, GREEN, BLUE)):
        assert np.abs(got[r, c].astype(int) - colour).max() <= 3, (encoding, colour, got[r, c])


def test_yuv422_with_an_odd_width_is_a_corrupt_frame():
    rows = np.zeros((4, 2 * 5), np.uint8)
    out = decode_raw(7, 5, message("yuv422", rows, 5))
    assert isinstance(out, Failure) and out.reason == "corrupt_frame"
    assert "yuv422" in out.cause and "got 5" in out.cause


@pytest.mark.parametrize("encoding", ["32FC1", "nv12"])
def test_unknown_encoding_is_unsupported_and_named(encoding: str):
    out = decode_raw(
        4,
        99,
        SimpleNamespace(encoding=encoding, width=2, height=2, step=8, is_bigendian=0, data=np.zeros(16, np.uint8)),
    )
    assert isinstance(out, Failure) and (out.index, out.stamp_ns, out.reason) == (4, 99, "unsupported_encoding")
    assert repr(encoding) in out.cause and all(name in out.cause for name in RAW_ENCODINGS)


@pytest.mark.parametrize("encoding", ["mono8", "mono16", "bgr8", "rgba8", "bayer_rggb8", "yuv422"])
def test_truncated_data_is_a_corrupt_frame_naming_the_numbers(encoding: str):
    bpp = RAW_ENCODINGS[encoding].bytes_per_pixel
    rows = np.zeros((6, 8 * bpp), np.uint8)
    msg = message(encoding, rows, 8, last_row_padded=False)
    need = msg.data.size
    msg.data = msg.data[: need - 1]
    out = decode_raw(2, 10, msg)
    assert isinstance(out, Failure) and out.reason == "corrupt_frame"
    assert f"8x6 step {8 * bpp + PAD} needs {need} bytes, message has {need - 1}" in out.cause


@pytest.mark.parametrize("width, height, step", [(0, 4, 0), (4, 0, 4), (4, 4, 3)])
def test_impossible_sizes_are_corrupt_frames(width: int, height: int, step: int):
    out = decode_raw(
        0,
        0,
        SimpleNamespace(
            encoding="mono8", width=width, height=height, step=step, is_bigendian=0, data=np.zeros(64, np.uint8)
        ),
    )
    assert isinstance(out, Failure) and out.reason == "corrupt_frame" and f"step {step}" in out.cause


# --- stage level: a SCAND Jackal bag re-published as raw images ---------------------------------

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
JPEG_TOPIC, RAW_TOPIC = "/camera/rgb/image_raw/compressed", "/camera/rgb/image_raw"
LOG_S = 6.0
STAGE_ENCODINGS = ("mono8", "mono16", "rgb8", "bgr8", "rgba8", "bgra8", *(f"bayer_{p}8" for p in BAYER), *YUV422)


@dataclasses.dataclass(frozen=True)
class Jackal:
    path: Path
    robot: str
    calibration: Path

    def frames(self, path: Path, out: Path) -> tuple[list, list[dict]]:
        """Ingest and video stages on ``path``: (problems of both, the one episode's frame rows)."""
        ref = SourceRef(path, path.name, "scand_jackal", self.robot, self.calibration)
        ingested = ingest_log(ref, DATASETS, EMBODIMENTS)
        episodes = sorted(ingested.timelines.items())
        result = undistort_log(path, DATASETS["scand_jackal"], episodes, self.calibration, None, out, source=path.name)
        ((ep_id, _),) = episodes
        return ingested.quarantine.to_pylist() + result.problems, pq.read_table(result.paths[ep_id]).to_pylist()


@pytest.fixture(scope="module")
def jackal(tmp_path_factory) -> Jackal:
    """A 6 s SCAND Jackal bag (128x96 JPEG pinhole camera: even width, as 4:2:2 needs) from the sample generator."""
    out = tmp_path_factory.mktemp("raw_logs")
    (out / "truth").mkdir()
    (out / "calibration").mkdir()
    jobs = plan_logs(SampleDataConfig(out=out, seed=5, minutes=0.1, width=384, height=216))
    job = next(j for j in jobs if j.spec.dataset == "scand_jackal")
    job = dataclasses.replace(job, spec=dataclasses.replace(job.spec, duration_s=LOG_S))
    cal = out / "calibration" / f"{job.spec.robot_instance}.json"
    write_json_atomic(job.calibration, cal)
    threads = cv2.getNumThreads()
    run_job(str(out), job, 90)
    cv2.setNumThreads(threads)  # rendering sets OpenCV to one thread for the whole process
    return Jackal(out / job.path, job.spec.robot_instance, cal)


@pytest.fixture(scope="module")
def jpeg_frames(jackal: Jackal, tmp_path_factory) -> list[dict]:
    """The JPEG path's frame rows (the reference)."""
    problems, rows = jackal.frames(jackal.path, tmp_path_factory.mktemp("jpeg"))
    assert problems == [] and rows
    return rows


def republish_raw(src: Path, dst: Path, encoding: str) -> None:
    """Copy a ROS1 bag with its JPEG images re-published as sensor_msgs/Image in ``encoding`` on
    RAW_TOPIC (the decoded JPEG's pixels encoded by :func:`encode`, rows padded by 8 bytes)."""
    store = ros1_typestore()
    image_type = "sensor_msgs/msg/Image"
    image_cls = store.types[image_type]
    with Ros1Reader(src) as reader, Ros1Writer(dst) as writer:
        out = {
            c.id: (writer.add_connection(RAW_TOPIC, image_type, typestore=store), image_type)
            if c.topic == JPEG_TOPIC
            else (writer.add_connection(c.topic, c.msgtype, typestore=store), c.msgtype)
            for c in reader.connections
        }
        for c, recv, raw in reader.messages():
            conn, msgtype = out[c.id]
            msg = store.deserialize_ros1(raw, c.msgtype)
            if c.topic == JPEG_TOPIC:
                bgr = cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR)
                m = message(encoding, encode(encoding, bgr), bgr.shape[1], pad=8)
                msg = image_cls(
                    header=msg.header,
                    height=m.height,
                    width=m.width,
                    encoding=encoding,
                    is_bigendian=0,
                    step=m.step,
                    data=m.data,
                )
            writer.write(conn, recv, store.serialize_ros1(msg, msgtype))


def _pixels(row: dict) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(row["jpeg"], np.uint8), cv2.IMREAD_COLOR)


@pytest.mark.parametrize("encoding", STAGE_ENCODINGS)
def test_raw_bag_gives_the_jpeg_paths_frames(jackal: Jackal, jpeg_frames: list[dict], tmp_path: Path, encoding: str):
    bag = tmp_path / f"{encoding}.bag"
    republish_raw(jackal.path, bag, encoding)
    problems, rows = jackal.frames(bag, tmp_path / "out")
    assert problems == []
    assert [r["tick"] for r in rows] == [r["tick"] for r in jpeg_frames]
    if encoding in ("rgb8", "bgr8", "rgba8", "bgra8"):  # the decoded JPEG's own pixels: the same bytes
        assert all(a["jpeg"] == b["jpeg"] for a, b in zip(rows, jpeg_frames))
        return
    for got, ref in zip(rows, jpeg_frames):
        a, b = _pixels(got), _pixels(ref)
        if encoding.startswith("mono"):
            assert np.abs(a[..., 0].astype(int) - a[..., 2]).max() <= 2, "grey replicated"
            b = cv2.cvtColor(cv2.cvtColor(b, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        # Bilinear demosaicing of the sharp, aliased synthetic renders measures 29..34 dB; 4:2:2 about 48.
        assert cv2.PSNR(a, b) > (28 if encoding.startswith("bayer") else 40), encoding


def test_raw_bags_in_every_encoding_build_to_shards(jackal: Jackal, tmp_path: Path, tiny_build):
    """One build over one re-published bag per encoding: every log gives episodes, frames for every
    tick with a frame, and training samples in the shards; validate passes."""
    from fleetdata.dags.manifest import validate_build

    raw = tmp_path / "raw"
    (raw / "calibration").mkdir(parents=True)
    (raw / "calibration" / f"{jackal.robot}.json").write_bytes(jackal.calibration.read_bytes())
    for encoding in STAGE_ENCODINGS:
        republish_raw(jackal.path, raw / f"{encoding}.bag", encoding)
    # 14 copies of one log: K=64 constrained anchors over their identical samples take minutes.
    raw_logs = [source("scand_jackal", raw, glob="*.bag", robot_instance=jackal.robot)]
    _, out, report = tiny_build("raw", sources=raw_logs, params=ALL_TRAIN_K8)
    assert not report.failed and validate_build(out) == []
    assert [q for q in pq.read_table(out / "quarantine.parquet").to_pylist() if q["reason"] != "missing_frame"] == []
    episodes = pq.read_table(out / "episodes.parquet").to_pylist()
    assert sorted(e["source"] for e in episodes) == sorted(f"{e}.bag" for e in STAGE_ENCODINGS)
    for e in episodes:
        assert pq.read_table(out / f"frames/{e['episode_id']}.parquet").num_rows > 0, e["source"]
    parts = sorted((out / "parquet/train").glob("part-*.parquet"))
    chunks = [e for p in parts for e in pq.read_table(p, columns=["episode_id"]).column("episode_id").to_pylist()]
    assert {e["episode_id"] for e in episodes} <= set(chunks), "every encoding's log reaches the shards"
