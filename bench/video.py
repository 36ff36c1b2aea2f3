"""Video benchmark: our one-pass remap against decoding alone and against the naive full-size path.

``run_bench(quick=False) -> dict`` makes a 1920x1080 fisheye H.264 clip with the sample-data
generator (one fleet segment: 300 frames, 100 with ``quick``) in a temporary folder, reads its
packets into memory, and measures in the same run, with the same decoder settings (PyAV h264,
single-threaded, as the video stage; no method adds decoder threads):

- ``decode_fps``: decoding only (frames stay in the decoder's YUV);
- ``ours_fps``: decode -> RemapPlan on the Y/U/V planes -> 352x128 BGR -> JPEG, the remap and JPEG
  of each frame on one helper thread while the next decodes, as the video stage does
  (:class:`fleetdata.pipeline.video.overlap.Overlap`);
- ``naive_fps``: decode -> BGR at full size -> cv2.fisheye.initUndistortRectifyMap per frame (what
  cv2.fisheye.undistortImage does on every call; with our rotation, so it shows the same level view)
  -> cv2.remap to 1920x1080 -> cv2.resize INTER_AREA to 352x128 -> JPEG;
- ``naive_cached_maps_fps``: the same with the maps built once (a stronger baseline, reported too);
- ``stage_fps``: the whole ``undistort_log`` (read the MCAP, decode, remap, JPEG, write Parquet;
  a fresh MapCache each run, as a build's video task has, so the plan build counts), and
  ``stage_vs_decode``: it against decoding the clip's packets alone, the two taking turns over the
  whole clip, each keeping its fastest turn;
- ``psnr_db``: ours against the supersampled oracle, BGR before JPEG, over every frame: each of the
  decoder's Y, U, V planes remapped exactly (float maps from the same camera model, bilinear) at
  ``ORACLE_SUPERSAMPLING`` x the output size from the full plane, area-averaged down (INTER_AREA),
  then the same colour matrix; so it measures the resampling filter alone;
- ``psnr_synthetic_db``: the same oracle comparison on one high-detail image (seeded 1/f noise,
  :func:`fractal_noise`, mono) through the clip's calibration and view: the rendered clip is smoother
  than camera footage, so this one shows aliasing the clip may not;
- ``psnr_vs_naive_db``: ours against the naive output, BGR before JPEG, over every frame.

Timing on a possibly shared machine: per GOP (a block that decodes on its own) the methods take
turns, several times, and each keeps its fastest turn; the clip's time is the sum over GOPs.
Process CPU times per frame are reported too. JPEG encoding is counted in ours and both naive
paths, not in decode-only. The naive paths run in turn on one thread, as a user would write them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from multiprocessing import get_context
from pathlib import Path

import av
import cv2
import numpy as np
from tqdm import tqdm

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.logs import open_log
from fleetdata.pipeline.logs.messages import ImageMsg
from fleetdata.pipeline.sample_data.generate import SampleDataConfig, plan_logs, run_job
from fleetdata.pipeline.video.calibration import Calibration, load_calibration
from fleetdata.pipeline.video.camera import CameraModel, CameraMount, OpenCVFisheye
from fleetdata.pipeline.video.codec import open_decoder, plane_view
from fleetdata.pipeline.video.overlap import Overlap
from fleetdata.pipeline.video.stage import undistort_log
from fleetdata.pipeline.video.undistort import (
    MapCache,
    RemapPlan,
    build_plan,
    source_pixels,
    supersampled,
    yuv_to_bgr_matrix,
)
from fleetdata.pipeline.video.view import TargetView, default_view
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.atomic import write_json_atomic

WIDTH, HEIGHT = 1920, 1080
JPEG_QUALITY = 90
VIDEO_TOPIC = "/camera/front/h264"
ORACLE_SUPERSAMPLING = 4  # oracle samples per output pixel and axis


def make_clip(out: Path, seconds: float, seed: int = 0) -> tuple[Path, Path, str]:
    """One 1920x1080 fleet segment of ``seconds`` under ``out``: (log dir, calibration JSON, robot)."""
    cfg = SampleDataConfig(out=out, seed=seed, minutes=seconds / 60, width=WIDTH, height=HEIGHT)
    job = next(j for j in plan_logs(cfg) if j.spec.dataset == "fleet")
    job = dataclasses.replace(job, spec=dataclasses.replace(job.spec, duration_s=seconds))
    for sub in ("truth", "calibration"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    robot = job.spec.robot_instance
    calibration = out / "calibration" / f"{robot}.json"
    write_json_atomic(job.calibration, calibration)
    # In a worker process, as the generator runs it: rendering sets process-wide OpenCV options.
    # Spawned: forking a process whose OpenCV / FFmpeg thread pools are running can deadlock the child.
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        pool.submit(run_job, str(out), job, JPEG_QUALITY).result()
    return out / job.path, calibration, robot


def read_packets(log_dir: Path, topic: str = VIDEO_TOPIC) -> list[bytes]:
    """The payloads of a topic's CompressedVideo messages, in file order."""
    packets: list[bytes] = []
    with open_log(log_dir, log_dir.name, load_datasets()["fleet"]) as log:
        for _, msg in log.read({"image": topic}):
            if not isinstance(msg, ImageMsg):
                raise ValueError(f"{log_dir}: a {topic} message does not read as an image ({msg})")
            packets.append(msg.data)
    return packets


def decode_all(packets: list[bytes], per_frame: Callable[[av.VideoFrame], None]) -> int:
    ctx = open_decoder("h264")  # the video stage's decoder settings
    n = 0
    for data in packets:
        for frame in ctx.decode(av.Packet(data)):
            per_frame(frame)
            n += 1
    for frame in ctx.decode(None):
        per_frame(frame)
        n += 1
    return n


def naive_rectification(mount: CameraMount, view: TargetView, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(R, P) for cv2.fisheye.initUndistortRectifyMap giving our view at the full ``size`` (w, h),
    with anisotropic pixels that cv2.resize to the view's size turns square. R rotates the camera's
    optical frame into the view's; P is the view's K scaled (pixel centres as cv2.resize maps them)."""
    R = view.R_base_optical().T @ mount.T_base_optical()[:3, :3]
    K = view.K
    sx, sy = size[0] / view.width_px, size[1] / view.height_px
    P = np.array(
        [
            [K[0, 0] * sx, 0.0, (K[0, 2] + 0.5) * sx - 0.5],
            [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    return R, P


OVERLAPPED = {"ours"}  # methods whose remap and JPEG run on the helper thread, as in the video stage


def _methods(calibration: Calibration, view: TargetView, plan: RemapPlan) -> dict[str, Callable]:
    cam, mount = calibration.camera, calibration.mount
    if not isinstance(cam, OpenCVFisheye) or mount is None:
        raise ValueError(f"{calibration.path}: the naive paths need an OpenCV fisheye camera and its mount")
    R, P = naive_rectification(mount, view, (WIDTH, HEIGHT))
    maps = cv2.fisheye.initUndistortRectifyMap(cam.K, cam.D, R, P, (WIDTH, HEIGHT), cv2.CV_16SC2)
    matrix = yuv_to_bgr_matrix()  # the sample encoder's BT.601 limited range, what FFmpeg assumes too
    size = (view.width_px, view.height_px)

    def ours(frame):
        return plan.apply_yuv420(*(plane_view(p) for p in frame.planes[:3]), matrix)

    def naive(frame):
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(cam.K, cam.D, R, P, (WIDTH, HEIGHT), cv2.CV_16SC2)
        full = cv2.remap(frame.to_ndarray(format="bgr24"), m1, m2, cv2.INTER_LINEAR)
        return cv2.resize(full, size, interpolation=cv2.INTER_AREA)

    def naive_cached_maps(frame):
        full = cv2.remap(frame.to_ndarray(format="bgr24"), *maps, cv2.INTER_LINEAR)
        return cv2.resize(full, size, interpolation=cv2.INTER_AREA)

    return {"ours": ours, "naive": naive, "naive_cached_maps": naive_cached_maps}


def _timed(packets: list[bytes], to_view: Callable | None, overlapped: bool = False) -> tuple[float, float]:
    """(wall seconds, process CPU seconds over all threads) to decode every packet, passing each
    frame through ``to_view`` and JPEG encoding (nothing when ``to_view`` is None); ``overlapped``:
    that on the helper thread while the next frame decodes (the video stage's :class:`Overlap`)."""
    jpeg = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]

    def encode(frame):
        cv2.imencode(".jpg", to_view(frame), jpeg)

    wall, cpu = time.perf_counter(), time.process_time()
    if to_view is None:
        decode_all(packets, lambda frame: None)
    elif overlapped:
        with Overlap[None]() as ahead:

            def submit(frame):
                for _, job in ahead.put(None, partial(encode, frame)):
                    assert job is not None  # every entry has a job
                    job.result()  # raises what the helper raised

            decode_all(packets, submit)
            for _, job in ahead.drain():
                assert job is not None
                job.result()
    else:
        decode_all(packets, encode)
    return time.perf_counter() - wall, time.process_time() - cpu


def gop_blocks(packets: list[bytes]) -> list[list[bytes]]:
    """The packets cut at every IDR access unit (NAL type 5): blocks that decode on their own."""

    def is_idr(data: bytes) -> bool:
        starts = [k + 3 for k in range(len(data) - 3) if data[k : k + 3] == b"\x00\x00\x01"]
        return any(data[k] & 0x1F == 5 for k in starts if k < len(data))

    cuts = [i for i, data in enumerate(packets) if i == 0 or is_idr(data[:4096])]
    return [packets[a:b] for a, b in zip(cuts, cuts[1:] + [len(packets)])]


def psnr_db(packets: list[bytes], ours: Callable, reference: Callable) -> float:
    """PSNR of ours against the reference over every frame (uint8 BGR, all pixels and channels)."""
    total = [0.0, 0]

    def per_frame(frame):
        a, b = ours(frame).astype(np.float64), reference(frame).astype(np.float64)
        total[0] += float(np.sum((a - b) ** 2))
        total[1] += a.size

    decode_all(packets, per_frame)
    mse = total[0] / total[1]
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def oracle_maps(
    camera: CameraModel, mount: CameraMount | None, view: TargetView, plane_scale: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Float32 (map_x, map_y) for cv2.remap at ORACLE_SUPERSAMPLING x the view's size: where each
    sub-pixel centre looks in a plane of 1 / ``plane_scale`` the frame's resolution (2: 4:2:0 chroma,
    sited as the remap plan sites it); rays that miss the lens or the image map outside the plane."""
    uv, valid = source_pixels(camera, mount, supersampled(view, ORACLE_SUPERSAMPLING))
    uv = (uv + 0.5) / plane_scale - 0.5
    map_x, map_y = (np.where(valid, uv[..., i], -64.0).astype(np.float32) for i in (0, 1))
    return map_x, map_y


def oracle_view(
    plane: np.ndarray, maps: tuple[np.ndarray, np.ndarray], view: TargetView, fill: float | tuple[float, ...]
) -> np.ndarray:
    """The reference resampling of ``plane`` into ``view``: bilinear from the whole plane at the
    supersampled ``maps`` (:func:`oracle_maps`), then each ORACLE_SUPERSAMPLING^2 block averaged."""
    fine = cv2.remap(plane, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
    return cv2.resize(fine, (view.width_px, view.height_px), interpolation=cv2.INTER_AREA)


def yuv420_oracle(camera: CameraModel, mount: CameraMount | None, view: TargetView) -> Callable:
    """frame -> the oracle's BGR view of a decoded yuv420 frame (planes resampled as
    :func:`oracle_view`, then the colour matrix ours uses)."""
    luma, chroma = oracle_maps(camera, mount, view), oracle_maps(camera, mount, view, plane_scale=2)
    matrix = yuv_to_bgr_matrix()

    def oracle(frame):
        y, u, v = (plane_view(p) for p in frame.planes[:3])
        yuv = cv2.merge(
            [oracle_view(y, luma, view, 16.0), oracle_view(u, chroma, view, 128.0), oracle_view(v, chroma, view, 128.0)]
        )
        return cv2.transform(yuv, matrix)

    return oracle


def fractal_noise(width: int, height: int, seed: int = 0, beta: float = 1.0, contrast: float = 40.0) -> np.ndarray:
    """(height, width) uint8 seeded 1/f**beta noise (amplitude spectrum; beta = 1 is as detailed as
    natural images at every scale, up to the pixel's Nyquist limit): mean 128, standard deviation
    ``contrast`` before clipping to 0..255. Periodic, so it has no edge discontinuity."""
    rng = np.random.default_rng(seed)
    freq = np.hypot(np.fft.rfftfreq(width)[None, :], np.fft.fftfreq(height)[:, None])
    freq[0, 0] = 1.0
    spectrum = (rng.standard_normal(freq.shape) + 1j * rng.standard_normal(freq.shape)) / freq**beta
    spectrum[0, 0] = 0.0
    field = np.fft.irfft2(spectrum, s=(height, width))
    return np.clip(np.rint(128 + contrast * field / field.std()), 0, 255).astype(np.uint8)


def psnr_synthetic_db(calibration: Calibration, view: TargetView) -> float:
    """PSNR of ours against the oracle on :func:`fractal_noise` at the bench's frame size, mono."""
    image = fractal_noise(WIDTH, HEIGHT)
    ours = build_plan(calibration.camera, calibration.mount, view, (WIDTH, HEIGHT), "gray").apply_gray(image)
    oracle = oracle_view(image, oracle_maps(calibration.camera, calibration.mount, view), view, 0)
    return float(cv2.PSNR(ours[..., 0], oracle))


def _stage_vs_decode(
    log_dir: Path, calibration_path: Path, robot: str, view: TargetView, out: Path, packets: list[bytes], repeats: int
) -> tuple[float, float, float]:
    """(stage fps, decode-only fps, stage cpu ms per frame) of the whole video stage on the clip and
    of decoding its packets alone (in memory), taking turns ``repeats`` times, each keeping its
    fastest turn (ingest first, untimed; each stage run with a fresh MapCache and output folder)."""
    datasets = load_datasets()
    ref = SourceRef(log_dir, log_dir.name, "fleet", robot, calibration_path)
    timelines = sorted(ingest_log(ref, datasets, load_embodiments()).timelines.items())
    stage, decode, cpu = float("inf"), float("inf"), float("inf")
    for rep in range(repeats):
        decode = min(decode, _timed(packets, None)[0])
        wall, cpu_s = time.perf_counter(), time.process_time()
        result = undistort_log(
            log_dir,
            datasets["fleet"],
            timelines,
            calibration_path,
            view,
            out / f"build-{rep}",
            JPEG_QUALITY,
            MapCache(),
            ref.source,
        )
        stage, cpu = min(stage, time.perf_counter() - wall), min(cpu, time.process_time() - cpu_s)
    frames = sum(result.frames.values())
    return frames / stage, len(packets) / decode, cpu / frames * 1e3


def run_bench(quick: bool = False, progress: bool = False) -> dict:
    """Run the benchmark (see the module docstring); returns one JSON-serialisable dict."""
    seconds, repeats, naive_repeats = (5.0, 3, 1) if quick else (15.0, 5, 2)
    with tempfile.TemporaryDirectory(prefix="fleetdata-bench-video-") as tmp:
        out = Path(tmp)
        log_dir, calibration_path, robot = make_clip(out, seconds)
        packets = read_packets(log_dir)
        blocks = gop_blocks(packets)
        calibration = load_calibration(calibration_path)
        view = default_view(calibration.camera)
        start = time.perf_counter()
        plan = MapCache().plan(calibration, view, (WIDTH, HEIGHT), "yuv420")
        plan_ms = (time.perf_counter() - start) * 1e3
        methods = _methods(calibration, view, plan)
        runs = {"decode": None, **methods}
        wall = dict.fromkeys(runs, 0.0)
        cpu = dict.fromkeys(runs, 0.0)
        _timed(packets, None)  # warm-up: caches, clocks, the decoder's first allocations
        with tqdm(total=len(blocks) * len(runs), desc="bench video", disable=not progress) as bar:
            # Per GOP, the methods take turns, each repeated, and each keeps its fastest repeat: on a
            # shared machine a busy spell then hurts all alike, and the sums approach the idle timings.
            for block in blocks:
                best = {name: (float("inf"), float("inf")) for name in runs}
                for rep in range(repeats):
                    for name, fn in runs.items():
                        if name != "naive" or rep < naive_repeats:
                            w, c = _timed(block, fn, name in OVERLAPPED)
                            best[name] = (min(best[name][0], w), min(best[name][1], c))
                for name in runs:
                    wall[name] += best[name][0]
                    cpu[name] += best[name][1]
                    bar.update(1)
        quality = psnr_db(packets, methods["ours"], yuv420_oracle(calibration.camera, calibration.mount, view))
        quality_vs_naive = psnr_db(packets, methods["ours"], methods["naive"])
        quality_synthetic = psnr_synthetic_db(calibration, view)
        stage, stage_decode, stage_cpu_ms = _stage_vs_decode(
            log_dir, calibration_path, robot, view, out, packets, repeats
        )
    n = len(packets)
    fps = {name: n / t for name, t in wall.items()}
    return {
        "decode_fps": round(fps["decode"], 1),
        "ours_fps": round(fps["ours"], 1),
        "naive_fps": round(fps["naive"], 1),
        "naive_cached_maps_fps": round(fps["naive_cached_maps"], 1),
        "stage_fps": round(stage, 1),
        "ours_vs_decode": round(fps["ours"] / fps["decode"], 3),
        "stage_vs_decode": round(stage / stage_decode, 3),
        "stage_decode_fps": round(stage_decode, 1),
        "ours_vs_naive": round(fps["ours"] / fps["naive"], 3),
        "ours_vs_naive_cached_maps": round(fps["ours"] / fps["naive_cached_maps"], 3),
        "psnr_db": round(quality, 2),
        "psnr_synthetic_db": round(quality_synthetic, 2),
        "psnr_vs_naive_db": round(quality_vs_naive, 2),
        "cpu_ms_per_frame": {name: round(t / n * 1e3, 2) for name, t in cpu.items()}
        | {"stage": round(stage_cpu_ms, 2)},
        "cpu_ours_vs_decode": round(cpu["decode"] / cpu["ours"], 3),
        "cpu_ours_vs_naive": round(cpu["naive"] / cpu["ours"], 3),
        "frames": len(packets),
        "source_size": [WIDTH, HEIGHT],
        "output_size": [view.width_px, view.height_px],
        "view": dataclasses.asdict(view),
        "view_id": view.view_id,
        "pre_filter": {
            "luma_levels": plan.planes[0].levels,
            "chroma_levels": plan.planes[1].levels,
            "luma_samples_per_px": plan.planes[0].supersampling ** 2,
            "luma_crop_xywh": list(plan.planes[0].crop),
        },
        "plan_build_ms": round(plan_ms, 1),
        "gops": len(blocks),
        "repeats": repeats,
        "naive_repeats": naive_repeats,
        "cpu_count": os.cpu_count(),
        "opencv_threads": cv2.getNumThreads(),
        "notes": {
            "timing": f"*_fps: wall clock; per GOP the methods take turns, {repeats} times each ({naive_repeats} "
            "for naive), and the fastest turn counts; summed over the clip; each turn opens its own "
            "decoder; cpu_*: process CPU time over all threads, the same way; packets read into "
            "memory before timing",
            "decoder": "PyAV h264, single-threaded, same for every method and the stage; ours and the stage "
            "remap and encode on one helper thread while the next frame decodes",
            "jpeg": f"ours, naive and naive_cached_maps include JPEG encoding (quality {JPEG_QUALITY}) of the "
            "352x128 output; decode_fps does not",
            "naive": "frame.to_ndarray('bgr24') -> cv2.fisheye.initUndistortRectifyMap per frame (as "
            "cv2.fisheye.undistortImage does) -> cv2.remap to 1920x1080 -> cv2.resize INTER_AREA",
            "naive_cached_maps": "as naive with the CV_16SC2 maps built once",
            "stage": f"undistort_log end to end: MCAP read, decode, remap, JPEG, Parquet write, remap-plan "
            f"build (fresh MapCache); stage_vs_decode: it and decode-only of the same packets (in memory, "
            f"whole clip, stage_decode_fps) take turns {repeats} times, each keeps its fastest turn",
            "psnr": f"psnr_db: ours vs the oracle (each Y/U/V plane remapped exactly, bilinear, at "
            f"{ORACLE_SUPERSAMPLING}x the output size from the full plane, INTER_AREA down by "
            f"{ORACLE_SUPERSAMPLING}, same colour matrix), BGR before JPEG, every frame, all pixels; "
            "psnr_synthetic_db: the same on seeded 1/f noise at the clip's size (mono, contrast 40); "
            "psnr_vs_naive_db: ours vs naive (its own BGR conversion, then a full-size remap, INTER_AREA)",
        },
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.video [--quick]``: print the result as one JSON object."""
    args = sys.argv[1:] if argv is None else argv
    print(json.dumps(run_bench(quick="--quick" in args, progress="--quiet" not in args)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
