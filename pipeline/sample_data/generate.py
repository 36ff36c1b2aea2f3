"""``fleetdata sample-data``: a deterministic, realistic set of logs with ground truth.

Output layout under OUT (all paths in the manifest are relative to OUT):
  scand/jackal_000.bag, scand/spot_000.bag   SCAND-layout ROS1 bags (JPEG pinhole cameras)
  sacson/sacson_000.bag                      SACSoN-layout ROS1 bag (JPEG dual fisheye)
  gnm/jackal_traj_000/                       GNM processed layout (traj_data.pkl + 4 Hz JPEGs), only
                                             when asked for (``--only gnm``)
  fleet/<robot>/<segment>/                   rosbag2 directories with MCAP (H.264 fisheye)
  fleet_long/<robot>/<segment>/              one 6.5-minute fleet segment whose wheel odometry drifts
                                             (2 % speed and 3 % yaw-rate scale error, 0.11 deg/s
                                             heading drift) with 2.5 Hz GPS of 1 m RMS error, as
                                             real long logs are; only when asked for (``--only
                                             fleet_long``)
  calibration/<robot_instance>.json          per-instance camera calibration and mounting
  truth/<log>.*                              ground-truth sidecars (see :mod:`.truth`)
  manifest.json                              what was made, from which seed

Same seed, minutes and size give byte-identical files, whatever the number of workers.
``width``/``height`` set the fleet video size; the public datasets' cameras keep their native
size scaled by ``width / 1920``.

OUT must be empty (or missing), or made by this generator (its ``manifest.json`` says so), unless
``force``; either way no file the generator did not write is replaced: a path it is about to
write must be absent or listed in its own manifest there (the writers replace only those, and
their own ``.<name>.tmp`` names). The manifest is written first listing what is being made, so an
interrupted run's files are still its own.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import queue
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from fleetdata.pipeline.sample_data.gnm_writer import write_gnm_folder
from fleetdata.pipeline.sample_data.jobs import LogJob, SampleDataConfig, instance_rng, log_seconds
from fleetdata.pipeline.sample_data.logs import LogSpec, OdomDrift, SensorSpec, synthesize_log
from fleetdata.pipeline.sample_data.releases import SAMPLE_RELEASES, release_module
from fleetdata.pipeline.sample_data.render import Renderer
from fleetdata.pipeline.sample_data.scene import make_scene
from fleetdata.pipeline.sample_data.truth import truth_files, write_truth
from fleetdata.pipeline.sample_data.writers import Topics, write_fleet_mcap, write_ros1_bag
from fleetdata.pipeline.video.calibration import assumed_pinhole
from fleetdata.pipeline.video.camera import (
    CameraModel,
    CameraMount,
    DualFisheye,
    OpenCVFisheye,
    PinholeRadtan,
    camera_from_dict,
)
from fleetdata.storage.atomic import write_json_atomic

GENERATOR = "fleetdata sample-data"  # the manifest's mark of a folder this generator made
FLEET_SEGMENT_S = 30.0
MIN_LOG_S = 20.0
FLEET_ROBOTS = ("fleet-017", "fleet-042")
GNM_RATE_HZ, GNM_ASSUMED_HFOV_DEG = 4.0, 90.0  # as schemas/datasets.yaml describes gnm_processed
# Made only when asked for by folder, or by a dataset only they hold: the GNM folder, the long
# fleet log and every release of releases.SAMPLE_RELEASES.
OPT_IN_FOLDERS = ("gnm", "fleet_long", *(release_module(r).FOLDER for r in SAMPLE_RELEASES))
LONG_LOG_S = 390.0
LONG_ROBOT = "fleet-099"
# Log start times (UTC ns): SCAND was recorded in autumn 2021 in Austin, the fleet in 2026.
SCAND_T0_NS = 1_636_300_000_000_000_000
FLEET_T0_NS = 1_780_000_000_000_000_000


class OutputFolderError(ValueError):
    """OUT holds files this generator did not write where it would write."""


def instance_calibration(
    seed: int, dataset: str, robot_instance: str, scale: float, fleet_size: tuple[int, int]
) -> dict:
    """Camera model and mounting of one robot instance, with instance-to-instance variation."""
    rng = instance_rng(seed, robot_instance)
    jit = lambda sigma: float(rng.normal(0.0, sigma))  # noqa: E731
    cam: CameraModel
    if dataset == "fleet":
        w, h = fleet_size
        f = 0.29 * w * (1 + jit(0.02))
        cam = OpenCVFisheye(
            w,
            h,
            f,
            f * (1 + jit(0.002)),
            w / 2 + jit(0.004 * w),
            h / 2 + jit(0.004 * w),
            0.02 + jit(0.005),
            -0.01 + jit(0.003),
            0.002 + jit(0.001),
            -0.0005 + jit(0.0002),
        )
        mount = CameraMount(0.30 + jit(0.01), jit(0.005), 0.55 + jit(0.02), jit(0.01), 0.30 + jit(0.03), jit(0.01))
    elif dataset in ("scand_jackal", "scand_spot"):
        w, h = max(64, round(640 * scale)), max(48, round(480 * scale))
        f = 0.82 * w * (1 + jit(0.01))
        cam = PinholeRadtan(
            w,
            h,
            f,
            f,
            w / 2 + jit(0.005 * w),
            h / 2 + jit(0.005 * w),
            -0.08 + jit(0.01),
            0.02 + jit(0.005),
            jit(0.0005),
            jit(0.0005),
        )
        height = 0.45 if dataset == "scand_jackal" else 0.70
        mount = CameraMount(0.20, 0.0, height + jit(0.01), jit(0.005), 0.15 + jit(0.02), jit(0.005))
    elif dataset == "gnm_processed":
        # What a GNM folder is taken to be (no calibration): pinhole, centred, level, looking ahead.
        w, h = max(64, round(640 * scale)), max(48, round(480 * scale))
        cam = assumed_pinhole(w, h, GNM_ASSUMED_HFOV_DEG).camera
        mount = CameraMount(0.0, 0.0, 0.45, 0.0, 0.0, 0.0)
    elif dataset == "sacson":
        side = max(64, round(640 * scale))

        def lens() -> OpenCVFisheye:
            return OpenCVFisheye(
                side,
                side,
                side / 3.35 * (1 + jit(0.01)),
                side / 3.35 * (1 + jit(0.01)),
                side / 2 + jit(0.003 * side),
                side / 2 + jit(0.003 * side),
                0.01 + jit(0.003),
                jit(0.002),
                0.0,
                0.0,
            )

        cam = DualFisheye(2 * side, side, lens(), lens())
        mount = CameraMount(0.0, 0.0, 0.90 + jit(0.01), jit(0.005), 0.10 + jit(0.02), jit(0.005))
    else:
        raise ValueError(f"no synthetic camera for dataset {dataset!r}")
    return {"robot_instance": robot_instance, "dataset": dataset, "camera": cam.to_dict(), "mount": mount.to_dict()}


def _fleet_segment(
    name: str, robot: str, duration_s: float, t0_ns: int, seed: tuple[int, ...], topics: Topics
) -> LogSpec:
    """A fleet segment: 20 Hz H.264 camera, 100 Hz odometry, 5 Hz GPS, interventions, in San Francisco."""
    return LogSpec(
        name=name,
        dataset="fleet",
        embodiment="fleet_delivery",
        robot_instance=robot,
        duration_s=duration_s,
        t0_ns=t0_ns,
        camera=SensorSpec(
            topics.image, 20.0, stamp_jitter_ms=1.0, latency_ms=45, latency_jitter_ms=10, drop_prob=0.002
        ),
        odom=SensorSpec(topics.odom, 100.0, stamp_jitter_ms=0.2, latency_ms=2),
        gps=SensorSpec(topics.gps, 5.0, stamp_jitter_ms=2.0, latency_ms=20),
        seed=seed,
        with_interventions=True,
        origin_lat_deg=37.7749,
        origin_lon_deg=-122.4194,
    )


def plan_logs(cfg: SampleDataConfig) -> list[LogJob]:
    """Which logs a config produces: fleet segments from two robots plus one bag per public set
    (only ``cfg.datasets``' logs when set; each log's bytes do not depend on which others are made)."""
    scale = cfg.width / 1920
    bag_s = log_seconds(cfg, MIN_LOG_S)
    n_seg = max(2, math.ceil(cfg.minutes * 60 / FLEET_SEGMENT_S))
    seg_s = min(FLEET_SEGMENT_S, max(MIN_LOG_S, cfg.minutes * 60 / n_seg))
    cal = lambda ds, robot: instance_calibration(cfg.seed, ds, robot, scale, (cfg.width, cfg.height))  # noqa: E731
    jobs = []
    bags = [
        (
            "scand_jackal",
            "jackal",
            "jackal-01",
            "scand/jackal_000.bag",
            Topics("/camera/rgb/image_raw/compressed", "/jackal_velocity_controller/odom"),
            15.0,
            50.0,
        ),
        ("scand_spot", "spot", "spot-01", "scand/spot_000.bag", Topics("/image_raw/compressed", "/odom"), 10.0, 30.0),
        (
            "sacson",
            "sacson_robot",
            "sacson-01",
            "sacson/sacson_000.bag",
            Topics("/fisheye_image/compressed", "/odometry"),
            15.0,
            25.0,
        ),
    ]
    for k, (ds, emb, robot, rel, topics, cam_hz, odom_hz) in enumerate(bags):
        spec = LogSpec(
            name=Path(rel).stem if ds != "sacson" else "sacson_000",
            dataset=ds,
            embodiment=emb,
            robot_instance=robot,
            duration_s=bag_s,
            t0_ns=SCAND_T0_NS + k * 3_600_000_000_000,
            camera=SensorSpec(
                topics.image, cam_hz, stamp_jitter_ms=1.0, latency_ms=30, latency_jitter_ms=8, drop_prob=0.003
            ),
            odom=SensorSpec(topics.odom, odom_hz, stamp_jitter_ms=0.3, latency_ms=3),
            seed=(cfg.seed, 1, k),
        )
        jobs.append(LogJob(spec, "ros1_bag", rel, topics, cal(ds, robot)))
    fleet_topics = Topics("/camera/front/h264", "/odom")
    for k in range(n_seg):
        robot = FLEET_ROBOTS[k % len(FLEET_ROBOTS)]
        name = f"{robot}_seg{k:04d}"
        spec = _fleet_segment(name, robot, seg_s, FLEET_T0_NS + k * 600_000_000_000, (cfg.seed, 2, k), fleet_topics)
        jobs.append(LogJob(spec, "ros2_mcap", f"fleet/{robot}/{name}", fleet_topics, cal("fleet", robot)))
    long_name = f"{LONG_ROBOT}_long0000"
    long_log = replace(
        _fleet_segment(
            long_name, LONG_ROBOT, LONG_LOG_S, FLEET_T0_NS + 100 * 600_000_000_000, (cfg.seed, 4, 0), fleet_topics
        ),
        odom=SensorSpec(fleet_topics.odom, 50.0, stamp_jitter_ms=0.2, latency_ms=2),
        gps=SensorSpec(fleet_topics.gps, 2.5, stamp_jitter_ms=2.0, latency_ms=20),
        odom_drift=OdomDrift(speed_scale=0.02, yaw_rate_scale=0.03, yaw_rate_bias_radps=0.002),
        gps_sigma_m=1.0 / math.sqrt(2),  # 1 m RMS horizontal error
    )
    jobs.append(
        LogJob(long_log, "ros2_mcap", f"fleet_long/{LONG_ROBOT}/{long_name}", fleet_topics, cal("fleet", LONG_ROBOT))
    )
    period_ns = int(1e9 / GNM_RATE_HZ)
    gnm = LogSpec(
        name="jackal_traj_000",
        dataset="gnm_processed",
        embodiment="jackal",
        robot_instance="gnm-01",
        duration_s=bag_s,
        t0_ns=-period_ns // 2,  # frame i at exactly i / 4 Hz, as the layout times it
        camera=SensorSpec("images", GNM_RATE_HZ, stamp_jitter_ms=0.0, latency_ms=0.0, latency_jitter_ms=0.0),
        odom=SensorSpec("traj_data", GNM_RATE_HZ, stamp_jitter_ms=0.0, latency_ms=0.0, latency_jitter_ms=0.0),
        seed=(cfg.seed, 3, 0),
    )
    jobs.append(
        LogJob(gnm, "gnm_folder", "gnm/jackal_traj_000", Topics("images", "traj_data"), cal("gnm_processed", "gnm-01"))
    )
    for release in SAMPLE_RELEASES:
        jobs.extend(release_module(release).plan_jobs(cfg))
    folder = lambda job: job.path.split("/")[0]  # noqa: E731
    if cfg.datasets is None:
        return [j for j in jobs if folder(j) not in OPT_IN_FOLDERS]
    # A name matches a dataset or the folder its logs are in (``scand``, ``gnm``); an opt-in log
    # only by its folder, or by a dataset that only opt-in logs hold (``gnm_processed``).
    wanted = set(cfg.datasets)
    unknown = wanted - {j.spec.dataset for j in jobs} - {folder(j) for j in jobs}
    if unknown:
        raise ValueError(f"no sample logs for dataset(s) {', '.join(sorted(unknown))}")
    regular = {j.spec.dataset for j in jobs if folder(j) not in OPT_IN_FOLDERS}
    return [
        j
        for j in jobs
        if folder(j) in wanted
        or (j.spec.dataset in wanted and (folder(j) not in OPT_IN_FOLDERS or j.spec.dataset not in regular))
    ]


def _job_frames(job: LogJob) -> int:
    return int(job.spec.duration_s * job.spec.camera.rate_hz)


def _job_cost(job: LogJob) -> float:
    cam = job.calibration["camera"]
    return _job_frames(job) * cam["width"] * cam["height"]


def _posts_clear_of_path(posts, xs: np.ndarray, ys: np.ndarray, clearance_m: float = 0.6) -> tuple:
    """Drop posts the robot would drive through (the renderer does not draw their insides)."""
    if not posts:
        return tuple(posts)
    tree = cKDTree(np.stack([xs[::10], ys[::10]], axis=1))
    dist, _ = tree.query([(p.x_m, p.y_m) for p in posts])
    return tuple(p for p, d in zip(posts, dist) if d > p.radius_m + clearance_m)


def run_job(
    out: str, job: LogJob, jpeg_quality: int, h264_bframes: int = 0, frames: queue.Queue | None = None, index: int = 0
) -> dict:
    """Synthesise, render and write one log with its truth; returns its manifest entry. Puts
    ``index`` on ``frames`` (when given) after each camera frame written."""
    out_dir = Path(out)
    truth = synthesize_log(job.spec)
    camera = camera_from_dict(job.calibration["camera"])
    mount = CameraMount.from_dict(job.calibration["mount"])
    xs, ys = truth.poses.x_m, truth.poses.y_m
    margin = 40.0
    scene_rng = np.random.default_rng(list(job.spec.seed) + [7])
    scene = make_scene(scene_rng, (xs.min() - margin, ys.min() - margin, xs.max() + margin, ys.max() + margin))
    scene = replace(scene, posts=_posts_clear_of_path(scene.posts, xs, ys))
    cv2.setNumThreads(1)  # one process per log already uses every core
    renderer = Renderer(camera, mount, scene)
    target = out_dir / job.path
    target.parent.mkdir(parents=True, exist_ok=True)
    on_frame = (lambda: frames.put(index)) if frames is not None else None  # noqa: E731
    if job.fmt == "ros1_bag":
        counts = write_ros1_bag(target, truth, renderer, job.topics, jpeg_quality, on_frame=on_frame)
    elif job.fmt == "gnm_folder":
        counts = write_gnm_folder(target, truth, renderer, jpeg_quality, on_frame=on_frame)
    elif job.fmt in SAMPLE_RELEASES:
        counts = release_module(job.fmt).write_log(out_dir, job, truth, renderer, jpeg_quality, on_frame)
    else:
        counts = write_fleet_mcap(target, truth, renderer, job.topics, on_frame=on_frame, h264_bframes=h264_bframes)
    sidecars = write_truth(out_dir / "truth", truth, job.calibration)
    return {
        "name": job.spec.name,
        "dataset": job.spec.dataset,
        "format": job.fmt,
        "path": job.path,
        "files": list(job.files),
        "robot_instance": job.spec.robot_instance,
        "duration_s": job.spec.duration_s,
        "calibration": f"calibration/{job.spec.robot_instance}.json",
        "topics": counts,
        "interventions": len(truth.interventions),
        "truth": sidecars,
    }


def _job_paths(job: LogJob) -> list[str]:
    """What one job writes, relative to OUT: the log, its calibration and its truth sidecars."""
    return [
        job.path,
        *job.files,
        f"calibration/{job.spec.robot_instance}.json",
        *truth_files(job.spec.name).values(),
    ]


def _own_paths(out: Path) -> set[str] | None:
    """The paths this generator's manifest in ``out`` lists (finished or in progress), or None
    when ``out`` has no manifest of this generator's."""
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or manifest.get("generator") != GENERATOR:
        return None
    listed = {"manifest.json", *manifest.get("writing", [])}
    for log in manifest.get("logs", []):
        listed |= {log["path"], log["calibration"], *log.get("files", []), *log["truth"].values()}
    return listed


def check_output_folder(out: Path, jobs: list[LogJob], force: bool) -> list[str]:
    """The paths the jobs will write, after checking ``out`` may take them: raises
    :class:`OutputFolderError` if ``out`` is non-empty and not this generator's (unless
    ``force``), or if one of those paths exists and is not listed as this generator's."""
    own = _own_paths(out)
    if own is None and not force and out.is_dir() and any(out.iterdir()):
        raise OutputFolderError(
            f"{out} is not empty and has no manifest.json of `{GENERATOR}`; choose an empty folder or pass --force"
        )
    paths = sorted({p for job in jobs for p in _job_paths(job)} | {"manifest.json"})
    foreign = [p for p in paths if p not in (own or set()) and ((out / p).exists() or (out / p).is_symlink())]
    if foreign:
        raise OutputFolderError(
            f"{out}: would replace {len(foreign)} path(s) it did not write, e.g. "
            f"{out / foreign[0]}; move them away first"
        )
    return paths


def _drain(frames: queue.Queue, bar: tqdm, seen: dict[int, int]) -> None:
    """Count every frame reported so far."""
    while True:
        try:
            i = frames.get_nowait()
        except queue.Empty:
            return
        seen[i] = seen.get(i, 0) + 1
        bar.update(1)


def _run_jobs(cfg: SampleDataConfig, jobs: list[LogJob], bar: tqdm) -> dict[int, dict]:
    """Every job's manifest entry by job index; ``bar`` moves per frame written (when enabled)."""
    out = Path(cfg.out)
    workers = cfg.workers or os.cpu_count() or 1
    order = sorted(range(len(jobs)), key=lambda i: -_job_cost(jobs[i]))
    entries: dict[int, dict] = {}
    seen: dict[int, int] = {}
    # "spawn": forking a process whose OpenCV/FFmpeg thread pools are running can deadlock the child.
    ctx = mp.get_context("spawn")
    with (
        ctx.Manager() if not bar.disable else nullcontext() as manager,
        ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool,
    ):
        frames = manager.Queue() if manager is not None else None
        futures = {
            pool.submit(run_job, str(out), jobs[i], cfg.jpeg_quality, cfg.h264_bframes, frames, i): i for i in order
        }
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            if frames is not None:
                _drain(frames, bar, seen)
            for fut in done:
                i = futures[fut]
                entries[i] = fut.result()
                # The plan's frame count is an estimate (dropped frames): end each log at it.
                bar.update(_job_frames(jobs[i]) - seen.get(i, 0))
                seen[i] = _job_frames(jobs[i])
    return entries


def generate(cfg: SampleDataConfig, progress: bool = True) -> dict:
    """Write the whole sample set; returns the manifest (also written to OUT/manifest.json).
    Raises :class:`OutputFolderError` before writing anything if OUT may not take it."""
    out = Path(cfg.out)
    jobs = plan_logs(cfg)
    paths = check_output_folder(out, jobs, cfg.force)
    for sub in ("truth", "calibration"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    # Claim what is about to be written first, so a re-run after an interruption owns it.
    write_json_atomic({"generator": GENERATOR, "writing": paths, "logs": []}, out / "manifest.json")
    calibrations = {j.spec.robot_instance: j.calibration for j in jobs}
    for robot, cal in sorted(calibrations.items()):
        write_json_atomic(cal, out / "calibration" / f"{robot}.json")
    bar = tqdm(total=sum(_job_frames(j) for j in jobs), unit="frame", desc="sample-data", disable=not progress)
    entries = _run_jobs(cfg, jobs, bar)
    bar.close()
    manifest = {
        "generator": GENERATOR,
        "seed": cfg.seed,
        "minutes": cfg.minutes,
        "fleet_video": {"width": cfg.width, "height": cfg.height, "rate_hz": 20, "codec": "h264"},
        "logs": [entries[i] for i in range(len(jobs))],
    }
    write_json_atomic(manifest, out / "manifest.json")
    return manifest
