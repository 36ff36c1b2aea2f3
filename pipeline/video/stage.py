"""Video stage: one log and its episodes' timelines -> one frames table per episode, plus problems.

Inputs: the log (any container :func:`fleetdata.pipeline.logs.open_log` reads), its dataset definition (image topic
candidates), ``(episode_id, TIMELINE table)`` pairs for the episodes cut from that log, the robot's
calibration file (any format :func:`fleetdata.pipeline.video.calibration.load_calibration` reads; a dataset
with ``camera.calibration: none`` gets :func:`fleetdata.pipeline.video.calibration.assumed_pinhole` per frame
size instead, one with ``camera.calibration: release`` the camera its adapter reads from the release),
the target view (None: :func:`dataset_view`: :func:`fleetdata.pipeline.video.view.default_view` of the
camera, with the dataset's ``camera.view_hfov_deg`` and ``camera.view_pitch_down_deg`` when set)
and a :class:`MapCache`. A calibration without a mount takes the dataset's ``camera.mount``.

Outputs: ``out_dir/frames/<episode_id>.parquet`` for every episode given (FRAMES schema, rows in
tick order, one per tick whose timeline ``frame_index`` >= 0 and whose frame decodes; ticks without
a frame get no row; written in row groups under a temporary name, then renamed), and a
:class:`VideoResult` with per-episode row counts, each episode's view geometry
(:class:`fleetdata.schemas.view.ViewGeometry`: the target view at the calibration's lens centre
and the share of its pixels that see the source image,
which the caller writes as ``layout.VIDEO_VIEWS``; none when no frame could be rendered) and the
problems, as :class:`Problem` and as QUARANTINE rows (stage "video"). Nothing raises for bad
input: a corrupt or truncated frame (and, for video, the frames that reference it up to the next
keyframe) loses only its ticks, reported as
one ``corrupt_frame`` problem per span and episode naming the file, the source frames and the tick
times (t_start_ns / t_end_ns: first and last tick that lost its frame); a damaged span no tick uses
is still reported, without an episode, with its frame stamps. A missing calibration, unreadable log
or missing topic loses the log's frames with one problem per episode. A view that sees less of the
source image than ``min_coverage`` (:data:`MIN_VIEW_COVERAGE`) renders none of that frame size's
frames: their ticks become ``low_view_coverage`` problems naming the file and the coverage (the
views still record the geometry, coverage and valid-pixel boundary), so the shards leave the
episode's targets out as for any lost frame.

The log is read once for all its episodes, streaming: memory holds the decoder's frames (at most
:data:`fleetdata.pipeline.video.overlap.DEPTH` of them waiting for their JPEG), the remap plan and at
most about a row group of JPEGs per episode. Each frame's remap and JPEG run on one helper thread
while the next frame decodes (:class:`fleetdata.pipeline.video.overlap.Overlap`); the results, and
so the files, are those of doing it in turn.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.pipeline.logs import LogBroken, LogError, open_log
from fleetdata.pipeline.logs.topics import pick_topics
from fleetdata.pipeline.video.calibration import (
    Calibration,
    CalibrationError,
    MissingCalibrationError,
    assumed_pinhole,
    calibration_from_document,
    load_calibration,
)
from fleetdata.pipeline.video.camera import CameraMount
from fleetdata.pipeline.video.decode import iter_frames
from fleetdata.pipeline.video.overlap import Overlap
from fleetdata.pipeline.video.pictures import Decoded, Failure
from fleetdata.pipeline.video.undistort import MapCache, RemapPlan
from fleetdata.pipeline.video.view import DEFAULT_PITCH_DOWN_DEG, TargetView, default_view
from fleetdata.schemas import layout
from fleetdata.schemas.problems import Problem, quarantine_rows, quarantine_table
from fleetdata.schemas.registry import DatasetDef
from fleetdata.schemas.validate import conform, schema_for
from fleetdata.schemas.view import ViewGeometry
from fleetdata.storage.atomic import temp_path, write_parquet_atomic

STAGE = "video"
STAGE_VERSION = "5"  # 2: per-sample pyramid levels and 2x2 supersampling (issue #16): every frame changes;
# 3: each episode's view geometry (views.json); 4: the view's coverage of the source image in views.json;
# 5: low_view_coverage drops a log's frames below min_view_coverage; views.json records the valid boundary
ROW_GROUP_ROWS = 256
# The least share of a view's pixels that must see the source image (``params.video.min_view_coverage``):
# below it the view is mostly black band (a mount or pitch that does not suit the camera), so its frames
# are dropped as low_view_coverage. Every packaged dataset's sample renders at 0.98 or more
# (tests/dags/test_mixture.py); the GND sample camera_info taken as level under the default 15-degree view, 0.80.
MIN_VIEW_COVERAGE = 0.9


@dataclass(frozen=True)
class VideoConfig:
    """The spec's ``params.video``: the frames' JPEG quality (1-100) and the view coverage below
    which an episode's frames are dropped (a share, 0-1)."""

    jpeg_quality: int = 90
    min_view_coverage: float = MIN_VIEW_COVERAGE


class LowCoverage(ValueError):
    """A frame size whose view sees too little of the source image (the message says how much)."""


@dataclass(frozen=True)
class VideoResult:
    """What ``undistort_log`` wrote and what it rejected."""

    frames: dict[str, int]  # episode_id -> rows in frames/<episode_id>.parquet
    paths: dict[str, Path]  # episode_id -> that file
    view_id: str | None  # None when no view could be set up (no calibration)
    problems: list[Problem]
    quarantine: pa.Table  # the problems as QUARANTINE rows, with their episode ids
    summary: dict = field(default_factory=dict)
    views: dict[str, ViewGeometry] = field(default_factory=dict)  # episode_id -> geometry of its frames


def encode_jpeg(bgr: np.ndarray, quality: int) -> bytes:
    """(h, w, 3) uint8 BGR -> JPEG bytes (libjpeg via OpenCV: deterministic for equal pixels)."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def render_view(plan: RemapPlan, frame: Decoded) -> np.ndarray:
    """A decoded frame through its remap plan: (h, w, 3) uint8 BGR target view."""
    if frame.layout == "yuv420":
        y, u, v = frame.planes
        assert frame.bgr_matrix is not None  # every yuv420 picture carries its colour transform
        return plan.apply_yuv420(y, u, v, frame.bgr_matrix, frame.full_range)
    if frame.layout == "gray":
        return plan.apply_gray(frame.planes[0])
    out = plan.apply_bgr(frame.planes[0])
    return cv2.cvtColor(out, cv2.COLOR_RGB2BGR) if frame.layout == "rgb" else out


def plan_layout(layout: str) -> str:
    """The remap layout for a decoded layout (rgb shares bgr's geometry; channels swap after the remap)."""
    return "bgr" if layout == "rgb" else layout


class _EpisodeFrames:
    """One episode's frames file: JPEGs and failures per tick, written in tick order as they resolve.

    The log is read in frame-index order, so once index i is processed every tick whose frame index
    (and every earlier tick's) is <= i is final, and that prefix can be written.
    """

    def __init__(self, episode_id: str, timeline: pa.Table, path: Path, view: TargetView):
        fi = timeline.column("frame_index").to_numpy()
        keep = np.flatnonzero(fi >= 0)
        keep = keep[np.argsort(timeline.column("tick").to_numpy()[keep], kind="stable")]
        self.episode_id, self.path, self.view = episode_id, path, view
        self.tick = timeline.column("tick").to_numpy()[keep]
        self.t_ns = timeline.column("t_ns").to_numpy()[keep]
        self.offset_ns = timeline.column("frame_offset_ns").to_numpy()[keep]
        self.frame_index = fi[keep].astype(np.int64)
        self.jpeg: list[bytes | None] = [None] * len(keep)
        self.failure: list[Failure | None] = [None] * len(keep)
        self.rows = 0
        self._resolved_after = np.maximum.accumulate(self.frame_index) if len(keep) else self.frame_index
        self._next = 0
        self._tmp = temp_path(path)
        self._writer: pq.ParquetWriter | None = None

    def advance(self, processed_index: int) -> None:
        """Every frame index <= processed_index is final: write whole row groups that are complete."""
        resolved = int(np.searchsorted(self._resolved_after, processed_index, side="right"))
        if resolved - self._next >= ROW_GROUP_ROWS:
            self._flush(resolved)

    def _table(self, sel: list[int]) -> pa.Table:
        n = len(sel)
        return conform(
            pa.table(
                {
                    "episode_id": pa.array([self.episode_id] * n, pa.string()),
                    "tick": self.tick[sel],
                    "t_ns": self.t_ns[sel],
                    "frame_offset_ns": self.offset_ns[sel],
                    "jpeg": pa.array([self.jpeg[k] for k in sel], pa.binary()),
                    "width": np.full(n, self.view.width_px, np.int16),
                    "height": np.full(n, self.view.height_px, np.int16),
                    "view_id": pa.array([self.view.view_id] * n, pa.string()),
                }
            ),
            "frames",
        )

    def _flush(self, upto: int) -> None:
        sel = [k for k in range(self._next, upto) if self.jpeg[k] is not None]
        if sel:
            if self._writer is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._writer = pq.ParquetWriter(self._tmp, schema_for("frames"), compression="zstd")
            self._writer.write_table(self._table(sel))
            self.rows += len(sel)
        for k in range(self._next, upto):
            self.jpeg[k] = None  # written: free the bytes
        self._next = upto

    def discard(self) -> None:
        """Drop the partial file (the stage failed part-way)."""
        if self._writer is not None:
            self._writer.close()
        self._tmp.unlink(missing_ok=True)

    def close(self) -> int:
        """Write what is left and rename into place; returns the row count."""
        self._flush(len(self.tick))
        if self._writer is None:
            write_empty_frames(self.path)
        else:
            self._writer.close()
            os.replace(self._tmp, self.path)
        return self.rows


def write_empty_frames(path: Path) -> None:
    """A FRAMES file with no rows (atomically), for an episode that got no frame."""
    write_parquet_atomic(conform(pa.Table.from_pylist([], schema=schema_for("frames")), "frames"), path)


class _Rows:
    """Which (episode, row) pairs show each source frame index."""

    def __init__(self, episodes: list[_EpisodeFrames]):
        fi = np.concatenate([e.frame_index for e in episodes] + [np.zeros(0, np.int64)])
        ep = np.concatenate([np.full(len(e.frame_index), k) for k, e in enumerate(episodes)] + [np.zeros(0, int)])
        row = np.concatenate([np.arange(len(e.frame_index)) for e in episodes] + [np.zeros(0, int)])
        order = np.argsort(fi, kind="stable")
        self.index = fi[order]
        self._pairs = list(zip(ep[order].tolist(), row[order].tolist()))

    def at(self, index: int) -> list[tuple[int, int]]:
        """(episode position, row) pairs showing source frame ``index``."""
        lo, hi = np.searchsorted(self.index, index, "left"), np.searchsorted(self.index, index, "right")
        return self._pairs[lo:hi]


def _span_detail(source: str, failures: list[Failure], n_ticks: int | None) -> str:
    """'<source>: source frames a..b (stamps ..) unusable, <what was lost>: <causes>'."""
    first, last = failures[0], failures[-1]
    stamps = "stamps unknown" if first.stamp_ns is None else f"stamps {first.stamp_ns}..{last.stamp_ns} ns"
    causes = list(dict.fromkeys(f.cause for f in failures))
    why = "; ".join(causes[:2]) + (f"; and {len(causes) - 2} more" if len(causes) > 2 else "")
    what = f"{n_ticks} tick(s) lost their frame" if n_ticks is not None else "no tick uses them"
    return f"{source}: source frames {first.index}..{last.index} ({stamps}) unusable, {what}: {why}"


def _episode_problems(source: str, ep: _EpisodeFrames) -> list[Problem]:
    """One problem per run of failed ticks with one reason (ticks without a frame index do not break a run)."""
    out: list[Problem] = []
    run: list[tuple[int, Failure]] = []  # (tick, its failure)

    def close_run() -> None:
        if run:
            fails = [f for _, f in run]
            distinct = sorted({f.index for f in fails})
            by_index = {f.index: f for f in fails}
            out.append(
                Problem(
                    fails[0].reason,
                    _span_detail(source, [by_index[i] for i in distinct], len(run)),
                    int(ep.t_ns[run[0][0]]),
                    int(ep.t_ns[run[-1][0]]),
                )
            )
            run.clear()

    for k, fail in enumerate(ep.failure):
        if fail is None or (run and run[-1][1].reason != fail.reason):
            close_run()
        if fail is not None:
            run.append((k, fail))
    close_run()
    return out


def _unused_problems(source: str, failures: list[Failure]) -> list[Problem]:
    """Damaged frames that no tick shows, one problem per run of consecutive indices and reason."""
    out: list[Problem] = []
    run: list[Failure] = []
    for f in failures + [None]:
        if run and (f is None or f.index != run[-1].index + 1 or f.reason != run[-1].reason):
            out.append(Problem(run[0].reason, _span_detail(source, run, None), run[0].stamp_ns, run[-1].stamp_ns))
            run = []
        if f is not None:
            run.append(f)
    return out


def _quarantine(source: str, rows: list[tuple[str | None, Problem]]) -> pa.Table:
    return quarantine_table(quarantine_rows(source, STAGE, rows))


def _whole_log_lost(
    source: str, episodes: Sequence[tuple[str, pa.Table]], out_dir: Path, reason: str, detail: str, view_id: str | None
) -> VideoResult:
    """Every episode gets an empty frames file and one problem: the log's frames are unusable."""
    rows: list[tuple[str | None, Problem]] = []
    paths = {}
    for ep_id, timeline in episodes:
        paths[ep_id] = out_dir / layout.FRAMES.format(episode_id=ep_id)
        write_empty_frames(paths[ep_id])
        t = timeline.column("t_ns").to_numpy()
        rows.append(
            (ep_id, Problem(reason, detail, int(t.min()) if len(t) else None, int(t.max()) if len(t) else None))
        )
    lost = sum(int((tl.column("frame_index").to_numpy() >= 0).sum()) for _, tl in episodes)
    return VideoResult(
        {ep: 0 for ep in paths},
        paths,
        view_id,
        [p for _, p in rows],
        _quarantine(source, rows),
        {"source": source, "episodes": len(paths), "frames": 0, "lost_ticks": lost},
    )


def undistort_log(
    log_path: str | Path,
    dataset: DatasetDef,
    episodes: Sequence[tuple[str, pa.Table]],
    calibration_path: str | Path | None,
    view: TargetView | None,
    out_dir: str | Path,
    jpeg_quality: int = VideoConfig.jpeg_quality,
    cache: MapCache | None = None,
    source: str | None = None,
    progress: bool = False,
    min_coverage: float = VideoConfig.min_view_coverage,
) -> VideoResult:
    """Undistort and resize every frame the episodes' timelines point at (see the module docstring).

    ``source``: the log's dataset-relative identity for problem texts and quarantine rows (default:
    the file name). ``cache``: remap plans shared across calls (a fresh one when None).
    ``min_coverage``: frames whose view sees less of the source image than this share are not
    rendered; their ticks are ``low_view_coverage`` problems (one per episode and run of ticks,
    naming the file and the measured coverage).
    """
    log_path, out_dir = Path(log_path), Path(out_dir)
    source = source or log_path.name
    cache = cache if cache is not None else MapCache()
    started, misses_before = time.perf_counter(), cache.misses
    assumed = dataset.camera is not None and dataset.camera.calibration == "none"
    from_release = dataset.camera is not None and dataset.camera.calibration == "release"
    try:
        log = open_log(log_path, source, dataset)
    except LogError as exc:
        return _whole_log_lost(source, episodes, out_dir, exc.reason, exc.detail, None)
    with log:
        try:
            if assumed:
                calibration = None  # made per frame size: see assumed_pinhole
            elif from_release:
                calibration = _release_calibration(log, source)
            elif calibration_path is None:
                raise CalibrationError(f"{source}: no calibration file given")
            else:
                calibration = load_calibration(calibration_path)
        except CalibrationError as exc:
            reason = (
                "bad_calibration"
                if not isinstance(exc, MissingCalibrationError)
                and (from_release or (calibration_path is not None and Path(calibration_path).exists()))
                else "missing_calibration"
            )
            return _whole_log_lost(source, episodes, out_dir, reason, f"{source}: {exc}", None)
        if calibration is not None:
            calibration = calibration.with_mount(packaged_mount(dataset))
        if view is None:
            view = dataset_view(dataset, calibration)
        try:
            topic = pick_topics(log.topics, dataset.topics, ("image",), ("image",), source)["image"]
        except LogError as exc:
            return _whole_log_lost(source, episodes, out_dir, exc.reason, exc.detail, view.view_id)
        eps = [
            _EpisodeFrames(ep_id, tl, out_dir / layout.FRAMES.format(episode_id=ep_id), view) for ep_id, tl in episodes
        ]
        try:
            unused, coverage, boundary = _stream(
                log,
                topic,
                eps,
                calibration,
                view,
                cache,
                jpeg_quality,
                source,
                progress,
                dataset.camera.assumed_hfov_deg if assumed and dataset.camera else None,
                packaged_mount(dataset),
                min_coverage,
            )
        except BaseException:
            for ep in eps:
                ep.discard()
            raise
    rows: list[tuple[str | None, Problem]] = [(ep.episode_id, p) for ep in eps for p in _episode_problems(source, ep)]
    rows += [(None, p) for p in _unused_problems(source, unused)]
    counts = {ep.episode_id: ep.close() for ep in eps}
    lost = sum(f is not None for ep in eps for f in ep.failure)
    summary = {
        "source": source,
        "episodes": len(eps),
        "frames": sum(counts.values()),
        "lost_ticks": lost,
        "seconds": round(time.perf_counter() - started, 3),
        "plans_built": cache.misses - misses_before,
    }
    return VideoResult(
        counts,
        {ep.episode_id: ep.path for ep in eps},
        view.view_id,
        [p for _, p in rows],
        _quarantine(source, rows),
        summary,
        # an assumed pinhole, or a calibration without a mounting: the lens position stays unknown
        {
            ep.episode_id: view.geometry(
                calibration.mount if calibration else packaged_mount(dataset), coverage, boundary
            )
            for ep in eps
        },
    )


def packaged_mount(dataset: DatasetDef) -> CameraMount | None:
    """The dataset entry's ``camera.mount`` (for calibrations that carry none), or None."""
    mount = dataset.camera.mount if dataset.camera else None
    zero = dict.fromkeys(("x_m", "y_m", "roll_rad", "pitch_rad", "yaw_rad"), 0.0)  # absent: 0 (registry)
    return None if mount is None else CameraMount.from_dict({**zero, **mount})


def dataset_view(dataset: DatasetDef, calibration: Calibration | None) -> TargetView:
    """The dataset's view: its pinned field of view and pitch where the entry gives them, else the
    defaults derived from this camera (``calibration`` None: the dataset's assumed pinhole, whose
    default view depends on its field of view only, not on the frame size)."""
    cam = dataset.camera
    if calibration is None:
        assert cam is not None and cam.assumed_hfov_deg is not None  # calibration 'none' (registry-checked)
        camera = assumed_pinhole(640, 480, cam.assumed_hfov_deg).camera
    else:
        camera = calibration.camera
    pitch = cam.view_pitch_down_deg if cam and cam.view_pitch_down_deg is not None else DEFAULT_PITCH_DOWN_DEG
    return default_view(camera, pitch_down_deg=pitch, hfov_deg=cam.view_hfov_deg if cam else None)


def _release_calibration(log, source: str) -> Calibration:
    """The camera a release adapter reads from its layout's own files; CalibrationError without one."""
    doc = log.release_calibration()
    if doc is None:
        raise CalibrationError(f"{source}: the release carries no camera calibration")
    return calibration_from_document(doc, f"{source} (release calibration)")


# A decoded item and the (episode, row) targets that use it, waiting for its JPEG.
_Pending = tuple[Decoded | Failure, list[tuple[int, int]]]


def _stream(
    log,
    topic: str,
    eps: list[_EpisodeFrames],
    calibration: Calibration | None,
    view: TargetView,
    cache: MapCache,
    jpeg_quality: int,
    source: str,
    progress: bool,
    assumed_hfov_deg: float | None,
    assumed_mount: CameraMount | None,
    min_coverage: float,
) -> tuple[list[Failure], float | None, tuple]:
    """Decode the topic once, filling every episode's rows; returns the failures no tick uses, the
    view's coverage of the source image (the least over the frame sizes planned; None when none was)
    and that plan's valid-pixel boundary. ``calibration`` None: the assumed pinhole of
    ``assumed_hfov_deg`` for each frame size, mounted at ``assumed_mount`` (the dataset's packaged
    mount; None: level at the base origin). A frame size below ``min_coverage`` renders nothing:
    its frames fail as low_view_coverage."""
    rows = _Rows(eps)
    wanted = np.unique(rows.index)
    unused: list[Failure] = []
    plans: dict[tuple[str, tuple[int, int]], RemapPlan | CalibrationError] = {}  # used on the helper thread only
    last = -1
    cause = f"the topic {topic} has fewer messages than the timeline points at"

    def jpeg_of(frame: Decoded) -> bytes:
        """The frame's JPEG (on the helper thread); raises the CalibrationError of its frame size."""
        key = (plan_layout(frame.layout), frame.size)
        if key not in plans:  # one lookup per frame size and layout, not per frame
            try:
                if calibration is None:
                    assert assumed_hfov_deg is not None  # see the docstring
                    camera = assumed_pinhole(*frame.size, assumed_hfov_deg).with_mount(assumed_mount)
                else:
                    camera = calibration
                plans[key] = cache.plan(camera, view, frame.size, key[0])
            except CalibrationError as exc:
                plans[key] = exc
        plan = plans[key]
        if isinstance(plan, CalibrationError):
            raise plan
        if plan.coverage < min_coverage:
            raise LowCoverage(
                f"the view sees the {frame.size[0]}x{frame.size[1]} source image with {plan.coverage:.1%} of its "
                f"pixels, below params.video.min_view_coverage {min_coverage:g} (a camera mount or view pitch that "
                "does not suit this camera: give the source or dataset camera.mount / view_pitch_down_deg)"
            )
        return encode_jpeg(render_view(plan, frame), jpeg_quality)

    def settle(entry: _Pending, job: Future | None) -> None:
        item, targets = entry
        if job is not None:
            try:
                jpeg = job.result()
            except CalibrationError as exc:
                item = Failure(item.index, item.stamp_ns, "bad_calibration", str(exc))
            except LowCoverage as exc:
                item = Failure(item.index, item.stamp_ns, "low_view_coverage", str(exc))
            else:
                for e, r in targets:
                    eps[e].jpeg[r] = jpeg
        if isinstance(item, Failure):
            if not targets:
                unused.append(item)
            for e, r in targets:
                eps[e].failure[r] = item
        for ep in eps:
            ep.advance(item.index)

    # Frame n renders and encodes on the helper thread while this one reads and decodes frame n + 1.
    with Overlap[_Pending]() as ahead:
        try:
            for item in iter_frames(log, topic, wanted, progress, source):
                last = item.index
                targets = rows.at(item.index)
                job = partial(jpeg_of, item) if isinstance(item, Decoded) and targets else None
                for done in ahead.put((item, targets), job):
                    settle(*done)
        except LogBroken as exc:  # the log breaks off: keep everything before it
            cause = exc.cause
        for done in ahead.drain():
            settle(*done)
    for i in wanted[wanted > last].tolist():
        for e, r in rows.at(i):
            eps[e].failure[r] = Failure(i, None, "unreadable", cause)
    planned = [p for p in plans.values() if isinstance(p, RemapPlan)]
    if not planned:
        return unused, None, ()
    worst = min(planned, key=lambda p: p.coverage)  # the first of equals: plans keep frame order
    return unused, worst.coverage, worst.boundary
