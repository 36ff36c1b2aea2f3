"""Arrow schemas of every table fleetdata writes: the single source of truth.

Each field carries metadata ``unit`` (SI unless named otherwise), ``frame`` (frame of reference,
REP-103: x forward, y left, yaw counter-clockwise) and ``doc``. Writers validate against these
schemas (see :mod:`fleetdata.schemas.validate`); readers may rely on them.

Conventions: times are integer nanoseconds (``*_ns``) on the source's header-stamp clock;
``tick`` is the index on an episode's exact 20 Hz grid (``t_ns = t_start_ns + tick * 50 ms``);
trajectories are flattened row-major ``[waypoint][dx, dy, dθ]``.
"""

from __future__ import annotations

from typing import Any

import pyarrow as pa

SCHEMA_VERSION = "1"
TICK_HZ = 20
TICK_NS = 1_000_000_000 // TICK_HZ
CONTEXT_FRAMES = 11
HORIZON_WAYPOINTS = 20
WAYPOINT_HZ = 5
WAYPOINT_STRIDE_TICKS = TICK_HZ // WAYPOINT_HZ  # ticks between waypoints (4)
HORIZON_TICKS = WAYPOINT_STRIDE_TICKS * HORIZON_WAYPOINTS  # the last waypoint is tick t + 80 (4 s)
CONTEXT_TICKS = CONTEXT_FRAMES - 1  # context frames before the target tick
IMAGE_WIDTH = 352
IMAGE_HEIGHT = 128
# Episode splits. train feeds every fitted quantity (scales, anchors); val is for model selection,
# eval for the open-loop benchmark (``fleetdata eval``), test is held out: none of them is ever fitted on.
SPLITS = ("train", "val", "eval", "test")
FITTED_SPLITS = ("train",)


def fitted_record(episodes: int, samples: int) -> dict[str, Any]:
    """What a fitted artefact saw (the manifest's ``fitted``, anchors.json's ``fitted_on``): the
    fitted splits and how many of their episodes and samples."""
    return {"splits": list(FITTED_SPLITS), "episodes": episodes, "samples": samples}


CONTROL_AUTONOMOUS = 0
CONTROL_MANUAL = 1
CONTROL_UNKNOWN = -1


def _f(name: str, type_: pa.DataType, doc: str, unit: str = "", frame: str = "", nullable: bool = False) -> pa.Field:
    meta = {"doc": doc}
    if unit:
        meta["unit"] = unit
    if frame:
        meta["frame"] = frame
    return pa.field(name, type_, nullable=nullable, metadata=meta)


def _schema(name: str, fields: list[pa.Field], doc: str) -> pa.Schema:
    return pa.schema(fields, metadata={"fleetdata.table": name, "fleetdata.schema_version": SCHEMA_VERSION, "doc": doc})


def _vec(n: int, type_: pa.DataType = pa.float32()) -> pa.DataType:
    return pa.list_(type_, n)


EPISODE_ID = _f("episode_id", pa.string(), "stable id: hash of dataset, source identity and segment index")

EPISODES = _schema(
    "episodes",
    [
        EPISODE_ID,
        _f("dataset", pa.string(), "dataset name from schemas/datasets.yaml"),
        _f("dataset_id", pa.int16(), "stable dataset id from schemas/datasets.yaml"),
        _f("embodiment_id", pa.int16(), "stable embodiment id from schemas/embodiments.yaml"),
        _f("robot_instance", pa.string(), "physical robot (serial / name) that recorded the log"),
        _f("source", pa.string(), "source identity: dataset-relative log name, never an absolute path"),
        _f("source_sha256", pa.string(), "sha256 of the source file's bytes"),
        _f("segment_index", pa.int32(), "index of this episode among those cut from the source"),
        _f("t_start_ns", pa.int64(), "time of tick 0", "ns", "source header-stamp clock"),
        _f("n_ticks", pa.int32(), "number of 20 Hz ticks"),
        _f("duration_s", pa.float64(), "n_ticks / 20", "s"),
        _f("camera_rate_hz", pa.float32(), "measured source camera rate", "Hz"),
        _f("odom_rate_hz", pa.float32(), "measured source odometry rate", "Hz"),
        _f("stamp_source", pa.string(), "'header' or 'receive' (fallback when header stamps are unusable)"),
        _f("frame_tolerance_ns", pa.int64(), "max |frame time - tick time| for a tick to hold a frame", "ns"),
        _f("has_gps", pa.bool_(), "episode has GPS fixes"),
        _f("has_control_mode", pa.bool_(), "episode has a control-mode topic"),
        _f("has_plan", pa.bool_(), "episode has the policy's planned path"),
        _f("calibration_id", pa.string(), "sha256 of the canonical camera calibration used"),
        _f("split", pa.string(), "train / val / eval / test: seeded hash of episode_id (schemas.tables.SPLITS)"),
    ],
    "one row per episode: a time-contiguous span of one source log",
)

TIMELINE = _schema(
    "timeline",
    [
        EPISODE_ID,
        _f("tick", pa.int32(), "index on the exact 20 Hz grid"),
        _f("t_ns", pa.int64(), "tick time", "ns", "source header-stamp clock"),
        _f("x_m", pa.float64(), "robot position x at t_ns (interpolated)", "m", "odom"),
        _f("y_m", pa.float64(), "robot position y at t_ns (interpolated)", "m", "odom"),
        _f("yaw_rad", pa.float64(), "robot heading at t_ns, unwrapped (continuous)", "rad", "odom"),
        _f("v_mps", pa.float32(), "forward speed", "m/s", "base_link"),
        _f("w_radps", pa.float32(), "yaw rate, counter-clockwise positive", "rad/s", "base_link"),
        _f(
            "lat_deg",
            pa.float64(),
            "GPS latitude interpolated at t_ns (null without a fix)",
            "deg",
            "WGS84",
            nullable=True,
        ),
        _f(
            "lon_deg",
            pa.float64(),
            "GPS longitude interpolated at t_ns (null without a fix)",
            "deg",
            "WGS84",
            nullable=True,
        ),
        _f("control_mode", pa.int8(), "0 autonomous, 1 manual (human), -1 unknown"),
        _f("frame_index", pa.int32(), "index of the source frame shown at this tick, -1 if none"),
        _f("frame_offset_ns", pa.int64(), "source frame time minus tick time", "ns"),
        _f("valid", pa.bool_(), "pose and frame present and trustworthy at this tick"),
    ],
    "one row per 20 Hz tick of an episode",
)

FRAMES = _schema(
    "frames",
    [
        EPISODE_ID,
        _f("tick", pa.int32(), "tick the frame belongs to"),
        _f("t_ns", pa.int64(), "tick time", "ns", "source header-stamp clock"),
        _f("frame_offset_ns", pa.int64(), "source frame time minus tick time", "ns"),
        _f("jpeg", pa.binary(), "undistorted 352x128 RGB frame, JPEG"),
        _f("width", pa.int16(), "image width", "px"),
        _f("height", pa.int16(), "image height", "px"),
        _f("view_id", pa.string(), "hash of the target view definition (fov, pitch, size)"),
    ],
    "one undistorted, resized frame per valid tick",
)

SAMPLES = _schema(
    "samples",
    [
        EPISODE_ID,
        _f("tick", pa.int32(), "target tick t (the newest context frame)"),
        _f("t_ns", pa.int64(), "time of tick t", "ns", "source header-stamp clock"),
        _f("dataset_id", pa.int16(), "stable dataset id"),
        _f("embodiment_id", pa.int16(), "stable embodiment id"),
        _f("robot_instance", pa.string(), "physical robot"),
        _f("split", pa.string(), "train / val / eval / test"),
        _f(
            "traj_m",
            _vec(HORIZON_WAYPOINTS * 3),
            "future (dx, dy, dθ) at t+0.2..t+4.0 s; dθ unwrapped",
            "m, m, rad",
            "robot frame at t",
        ),
        _f("traj_norm", _vec(HORIZON_WAYPOINTS * 3), "xy / scale_m clipped to [-1,1], dθ / π", "1", "robot frame at t"),
        _f(
            "vo",
            _vec((CONTEXT_FRAMES - 1) * 3),
            "frame-to-frame (dx, dy, dθ) between consecutive context frames: for k = 0..9, from tick "
            "t-(10-k)·context_stride to the next context tick, context_stride ticks later",
            "m, m, rad",
            "robot frame of the earlier frame",
        ),
        _f(
            "context_stride",
            pa.int16(),
            "ticks between consecutive context frames (the dataset's context_stride s, >= 1): the context of "
            "target t is ticks t-10·s, t-9·s, …, t",
            "ticks",
        ),
        _f(
            "context_distinct_frames",
            pa.int16(),
            "distinct source camera frames (timeline frame_index) among the 11 context ticks, 1..11: 11 when "
            "every context frame is its own camera image; fewer when a camera slower than 20 / s Hz repeats frames",
        ),
        _f(
            "camera_rate_hz",
            pa.float32(),
            "measured rate of the episode's source camera (episodes.camera_rate_hz): each tick shows its "
            "nearest frame, at most half a frame period off; below 20 / context_stride Hz context frames repeat",
            "Hz",
        ),
        _f(
            "odom_rate_hz",
            pa.float32(),
            "measured rate of the episode's source poses (episodes.odom_rate_hz): traj_m and vo are poses "
            "interpolated at the ticks, so below 5 Hz (NAVSIM's 2 Hz) waypoints lie between source poses",
            "Hz",
        ),
        _f("goal_xy_m", _vec(2), "goal point", "m", "robot frame at t"),
        _f("goal_source", pa.string(), "'gps' or 'odometry'"),
        _f(
            "goal_fit_rms_m",
            pa.float32(),
            "GPS goals: residual RMS of the local rigid fit of GPS onto odometry that "
            "brought the fix into the odom frame; null for odometry goals",
            "m",
            nullable=True,
        ),
        _f("scale_m", pa.float32(), "dataset scale factor s_d used for traj_norm", "m"),
        _f("stationary", pa.bool_(), "robot essentially stopped over the horizon"),
        _f("reversing", pa.bool_(), "robot drives backwards within the horizon"),
        _f("near_intervention", pa.bool_(), "a human intervention starts within the horizon"),
        _f("clipped", pa.bool_(), "some normalised waypoint was clipped"),
        _f("anchor_id", pa.int16(), "nearest of the K anchors (null before the anchor stage)", nullable=True),
    ],
    "one training sample per tick with full context and horizon",
)

CHUNKS = _schema(
    "chunks",
    [
        _f("chunk_id", pa.string(), "'<episode_id>_<first target tick:06d>', dot-free (a WebDataset key)"),
        EPISODE_ID,
        _f("dataset_id", pa.int16(), "stable dataset id"),
        _f("embodiment_id", pa.int16(), "stable embodiment id"),
        _f("robot_instance", pa.string(), "physical robot"),
        _f("split", pa.string(), "train / val / eval / test (of the episode)"),
        _f("first_tick", pa.int32(), "tick of frames[0]; frames[i] is tick first_tick + i"),
        _f(
            "context_stride",
            pa.int16(),
            "ticks s between consecutive context frames of every target here (the samples' context_stride): "
            "the window of target tick t is frames[t - first_tick - 10·s : t - first_tick + 1 : s]",
            "ticks",
        ),
        _f(
            "frames",
            pa.list_(pa.binary()),
            "every tick's 352x128 JPEG from first_tick to the last target tick, no gaps (10·s ticks before the "
            "first target, then the targets' span)",
        ),
        _f(
            "target_ticks",
            pa.list_(pa.int32()),
            "ascending ticks of the samples this chunk holds, each >= first_tick + 10·s; per-target lists below "
            "are in this order",
        ),
        _f(
            "traj_m",
            pa.list_(_vec(HORIZON_WAYPOINTS * 3)),
            "per target: future trajectory",
            "m, m, rad",
            "robot frame at target",
        ),
        _f(
            "traj_norm",
            pa.list_(_vec(HORIZON_WAYPOINTS * 3)),
            "per target: normalised trajectory",
            "1",
            "robot frame at target",
        ),
        _f(
            "vo",
            pa.list_(_vec((CONTEXT_FRAMES - 1) * 3)),
            "per target: VO labels between consecutive context frames (s ticks apart)",
            "m, m, rad",
            "robot frame of the earlier frame",
        ),
        _f(
            "context_distinct_frames",
            pa.list_(pa.int16()),
            "per target: distinct source camera frames among its 11 context frames (1..11)",
        ),
        _f("goal_xy_m", pa.list_(_vec(2)), "per target: goal point", "m", "robot frame at target"),
        _f("goal_source", pa.list_(pa.string()), "per target: 'gps' or 'odometry'"),
        _f("stationary", pa.list_(pa.bool_()), "per target: robot essentially stopped over the horizon"),
        _f("reversing", pa.list_(pa.bool_()), "per target: robot drives backwards within the horizon"),
        _f("near_intervention", pa.list_(pa.bool_()), "per target: a human intervention starts within the horizon"),
        _f("clipped", pa.list_(pa.bool_()), "per target: some normalised waypoint was clipped"),
        _f("anchor_id", pa.list_(pa.int16()), "per target: nearest anchor, -1 before the anchor stage"),
        _f("scale_m", pa.float32(), "dataset scale factor s_d used for traj_norm", "m"),
        _f("camera_rate_hz", pa.float32(), "the episode's measured source camera rate (samples.camera_rate_hz)", "Hz"),
        _f("odom_rate_hz", pa.float32(), "the episode's measured source pose rate (samples.odom_rate_hz)", "Hz"),
    ],
    "shard rows: chunks of consecutive frames of one episode with every target's labels",
)

PREFERENCE_PAIRS = _schema(
    "preference_pairs",
    [
        _f("pair_id", pa.string(), "episode_id, intervention index and tick"),
        EPISODE_ID,
        _f("tick", pa.int32(), "tick t of the context's newest frame"),
        _f("t_ns", pa.int64(), "time of tick t", "ns", "source header-stamp clock"),
        _f("intervention_index", pa.int32(), "index of the intervention within the episode"),
        _f("robot_instance", pa.string(), "physical robot"),
        _f("dataset_id", pa.int16(), "stable dataset id"),
        _f("embodiment_id", pa.int16(), "stable embodiment id"),
        _f(
            "x_plus_m",
            _vec(HORIZON_WAYPOINTS * 3),
            "the human's executed motion: (dx, dy, dθ) at t+0.2..t+4.0 s where x_plus_valid, 0 after the hand-back",
            "m, m, rad",
            "robot frame at t",
        ),
        _f(
            "x_plus_valid",
            _vec(HORIZON_WAYPOINTS, pa.bool_()),
            "per waypoint k = 0..19 (time t+0.2·(k+1) s): true when it lies at or before the hand-back (the "
            "intervention's end_ns - end_err_ns), i.e. the human drove it; false after it (the policy drives "
            "again; x_plus_m holds 0 there and must be ignored). A leading run of trues: the hand-back comes at "
            "least the preferences config's min_human_s (default 1.0 s) after t",
        ),
        _f(
            "x_minus_m",
            _vec(HORIZON_WAYPOINTS * 3),
            "policy's last plan before takeover",
            "m, m, rad",
            "robot frame at t",
        ),
        _f("h_plus", pa.int16(), "anchor id of x+: nearest over its x_plus_valid waypoints only"),
        _f("h_minus", pa.int16(), "anchor id of x-"),
        _f("plan_age_ns", pa.int64(), "t minus the plan's header stamp", "ns"),
        _f("context_frames", pa.list_(pa.binary()), "11 context frames, JPEG"),
    ],
    "(context, x+, x-) pairs from human interventions",
)

INTERVENTIONS = _schema(
    "interventions",
    [
        _f("source", pa.string(), "source identity (dataset-relative log name)"),
        _f("dataset_id", pa.int16(), "stable dataset id"),
        _f("embodiment_id", pa.int16(), "stable embodiment id"),
        _f("robot_instance", pa.string(), "physical robot"),
        _f("log_index", pa.int32(), "index of the intervention within the log, in time order"),
        _f("episode_id", pa.string(), "episode whose tick span holds the start (null: none)", nullable=True),
        _f("intervention_index", pa.int32(), "index within that episode, as in preference_pairs", nullable=True),
        _f(
            "start_ns",
            pa.int64(),
            "takeover time: midpoint of the last non-manual and first manual message",
            "ns",
            "source header-stamp clock",
        ),
        _f(
            "end_ns",
            pa.int64(),
            "hand-back time: midpoint of the last manual and next non-manual message",
            "ns",
            "source header-stamp clock",
        ),
        _f("duration_s", pa.float64(), "end_ns - start_ns", "s"),
        _f("start_err_ns", pa.int64(), "bound on the start's error: half the gap between those messages", "ns"),
        _f("end_err_ns", pa.int64(), "bound on the end's error", "ns"),
        _f("open_start", pa.bool_(), "the log begins in manual: start is its first message, not a takeover"),
        _f("open_end", pa.bool_(), "the log ends in manual: end is its last message"),
        _f(
            "plan_stamp_ns",
            pa.int64(),
            "header stamp of the policy's last plan before the takeover",
            "ns",
            "source header-stamp clock",
            nullable=True,
        ),
        _f("n_pairs", pa.int32(), "preference pairs made from this intervention"),
    ],
    "debounced human interventions (manual control spans) per log",
)

QUARANTINE = _schema(
    "quarantine",
    [
        _f("source", pa.string(), "source identity (dataset-relative log name)"),
        _f("stage", pa.string(), "stage that rejected it"),
        _f("reason", pa.string(), "machine-readable reason code, see schemas.tables.QUARANTINE_REASONS"),
        _f("detail", pa.string(), "human-readable explanation naming the file and what is wrong"),
        _f("episode_id", pa.string(), "affected episode, if any", nullable=True),
        _f("t_start_ns", pa.int64(), "start of the rejected span", "ns", nullable=True),
        _f("t_end_ns", pa.int64(), "end of the rejected span", "ns", nullable=True),
    ],
    "everything rejected: nothing is dropped silently",
)

QUARANTINE_REASONS = {
    "unreadable": "file cannot be opened or parsed (truncated, corrupt, wrong format)",
    "undecodable_message": "one message that does not deserialise (topic and time in the detail); the rest is kept",
    "unreadable_file": "a file under a source root that cannot be read at all (permissions, broken link, I/O error)",
    "missing_topic": "a required topic is absent",
    "wrong_schema": "a topic has an unexpected message type or schema",
    "missing_calibration": "no camera calibration for the robot instance",
    "bad_calibration": "a calibration file that cannot be read or does not fit the frames",
    "nan_pose": "odometry with non-finite values",
    "stamp_order": "stamps out of order or duplicated",
    "camera_gap": "no camera frame within tolerance of a tick",
    "clock_jump": "the clock jumps backwards or far forward",
    "odom_gap": "odometry missing for longer than the allowed gap",
    "teleport": "pose jump faster than the embodiment's speed limit",
    "too_short": "span shorter than context plus horizon",
    "corrupt_frame": "an image or video packet fails to decode",
    "low_view_coverage": "the 352x128 view sees the source image with less than params.video.min_view_coverage of "
    "its pixels (default 0.9; the detail gives the measured share): a camera mount or view pitch that does not suit "
    "the camera, so that frame size's frames are not rendered",
    "no_keyframe_yet": "video frames before the stream's first keyframe (a recording that starts mid-GOP)",
    "unsupported_encoding": "an image encoding or video format no decoder here reads (named in the detail)",
    "gps_unusable": "an episode's GPS fixes disagree with its odometry (or leave the rotation unobservable) for "
    "most of its goals, which are then odometry goals (the detail gives the fit residuals)",
    "task_failed": "a build task raised an exception",
    "missing_frame": "targets left out of the shards: one of their 11 context frames (ticks t-10·s … t, s the "
    "context_stride) is not there, or a frame between two (a chunk holds every tick)",
    "tracking_restart": "the source's visual odometry restarted in a new frame (its pose back at the origin): the "
    "new frame's first pose is withheld and the log split there",
    # A message that deserialises but whose time cannot be this log's: not undecodable_message,
    # whose message did not deserialise (pipeline.ingest.read_log: screen_stamps).
    "absurd_stamp": "messages whose header stamp or receive time is absurd for their log (more than 24 h, or twice "
    "the log's interquartile range, from its median time: e.g. decades ahead, or 1970), skipped; counted per topic",
    "bad_gps_fix": "GPS fixes with a non-finite or out-of-range latitude or longitude (|lat| > 90, |lon| > 180), "
    "dropped; counted per log",
}

TABLES: dict[str, pa.Schema] = {
    s.metadata[b"fleetdata.table"].decode(): s
    for s in (EPISODES, TIMELINE, FRAMES, SAMPLES, CHUNKS, PREFERENCE_PAIRS, INTERVENTIONS, QUARANTINE)
}

PREDICTIONS = _schema(
    "predictions",
    [
        _f("sample_key", pa.string(), "'<episode_id>_<tick:06d>' (schemas.shard_format.sample_key)"),
        _f(
            "candidates",
            pa.list_(pa.float32()),
            "K candidate trajectories, flattened [candidate][waypoint][dx, dy, dθ]: K·20·3 values, waypoints at "
            "t+0.2..t+4.0 s",
            "m, m, rad",
            "robot frame at t",
        ),
        _f("scores", pa.list_(pa.float32()), "K finite confidences, one per candidate in order; higher = more likely"),
    ],
    "a trajectory predictor's output per sample, read by fleetdata eval (fleetdata.evaluation)",
)
