"""One log -> a :class:`~fleetdata.pipeline.ingest.raw.RawLog` (streams without pixels), through the log layer.

Reads the dataset's image, odometry, GPS and control-mode topics (``pipeline.logs`` picks them:
image and odometry required) in one streaming pass; image payloads are deserialised only to
read their stamps and discarded (the video stage re-reads them by index). Clock: header stamps,
unless the image or odometry topic has none at all, then receive times for every stream
(``stamp_source='receive'``). Odometry without velocities (PoseStamped, tf, GNM) gets them from
the poses: forward speed = displacement along the heading per second, yaw rate = unwrapped yaw
change per second (central differences in stamp order). A dataset with ``heading: travel`` (a
head-worn camera's pose turns with the head) gets its yaw from the direction of travel
(:mod:`fleetdata.pipeline.ingest.heading`) and its velocities derived from those poses likewise.

A message that does not deserialise costs only itself (one ``undecodable_message`` problem per
topic, counting them, with the first one's cause and the receive-time span; a release reader's
BadMsg may carry its own ``reason``, e.g. ``tracking_restart``); a log that breaks
off part-way keeps what came before, with a problem.

Absurd times (:func:`screen_stamps`): a message whose time cannot belong to this recording (e.g.
stamped decades ahead, or in 1970 in a 2026 log) is skipped, one ``absurd_stamp`` problem per
topic counting them. On each clock the log uses (receive times always; header stamps on the
header clock, a zero header meaning "none") the plausible window is the median of all the log's
read messages' times on that clock +- ``max(ABSURD_MARGIN_NS, ABSURD_IQR_FACTOR x their
interquartile range)``: 24 h, or twice the spread of the middle half of the log for a log longer
than about a day, so no message of a contiguous recording is ever outside it and a minority of
stray stamps cannot move it. A time before 1970 (negative) is absurd wherever the median is. A
message with a fine header stamp but an absurd receive time is skipped too (its record is
damaged; it would also sort into the wrong place by receive time). Clock jumps of less than the
margin are the timeline's (``clock_jump``, ``odom_gap``).

GPS fixes (status >= 0) with a non-finite or out-of-range latitude or longitude (|lat| > 90,
|lon| > 180) are dropped, one ``bad_gps_fix`` problem per log counting them.
"""

from __future__ import annotations

from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from fleetdata.pipeline.ingest.heading import travel_heading
from fleetdata.pipeline.ingest.raw import ControlStream, FrameStream, GpsStream, PoseStream, RawLog
from fleetdata.pipeline.logs import LogBroken, LogError, open_log
from fleetdata.pipeline.logs.messages import (
    TF_TYPE,
    BadMsg,
    ControlMsg,
    GpsMsg,
    ImageMsg,
    PoseMsg,
    pick_clock,
    stamp_on,
)
from fleetdata.pipeline.logs.topics import pick_topics
from fleetdata.schemas.problems import Problem
from fleetdata.schemas.registry import DatasetDef

READ_ROLES = ("image", "odom", "gps", "control_mode")
NS_LIMIT = 2**63  # stamps are int64 ns (up to the year 2262); a larger one is a damaged record
NS = 1_000_000_000
ABSURD_MARGIN_NS = 24 * 3600 * NS  # the least distance from a log's median time that is absurd
ABSURD_IQR_FACTOR = 2.0  # ... or this many interquartile ranges, for logs longer than about a day
EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


def read_raw_log(path: Path, ds: DatasetDef, source: str, robot_instance: str, source_sha256: str) -> RawLog:
    """Stream one log into a RawLog; raises LogError when it cannot be used at all."""
    with open_log(path, source, ds) as log:
        topics = pick_topics(log.topics, ds.topics, (*READ_ROLES, "plan"), ("image", "odom"), source)
        if log.topics[topics["odom"]] == TF_TYPE and ds.tf_frames is None:
            raise LogError(
                "wrong_schema",
                f"{source}: odometry topic {topics['odom']} is tf; the dataset "
                f"{ds.name!r} must name the frame pair to read (tf_frames: [parent, child])",
            )
        cols: dict[str, list] = {role: [] for role in READ_ROLES}
        bad: dict[tuple[str, str], list[BadMsg]] = {}  # (role, reason): a BadMsg may name its reason
        problems: list[Problem] = []
        try:
            for role, rec in log.read({r: t for r, t in topics.items() if r in READ_ROLES}, tf_frames=ds.tf_frames):
                # A time int64 cannot hold is a damaged record; one it holds but before 1970 is an
                # absurd time (screen_stamps), e.g. a ROS1 uint32 stamp after 2038 read as int32.
                if not isinstance(rec, BadMsg) and not (
                    -NS_LIMIT <= rec.recv_ns < NS_LIMIT and -NS_LIMIT <= rec.header_ns < NS_LIMIT
                ):
                    rec = BadMsg(
                        role,
                        -1,
                        rec.recv_ns,
                        f"a message of {topics[role]} has a stamp outside the int64 "
                        f"ns range (header {rec.header_ns}, receive {rec.recv_ns})",
                    )
                if isinstance(rec, BadMsg):
                    bad.setdefault((role, rec.reason), []).append(rec)
                elif isinstance(rec, ImageMsg):
                    cols[role].append((rec.header_ns, rec.recv_ns, rec.index))
                elif isinstance(rec, PoseMsg):
                    cols[role].append(
                        (rec.header_ns, rec.recv_ns, rec.x_m, rec.y_m, rec.yaw_rad, rec.v_mps, rec.w_radps)
                    )
                elif isinstance(rec, GpsMsg):
                    cols[role].append((rec.header_ns, rec.recv_ns, rec.lat_deg, rec.lon_deg, rec.status))
                elif isinstance(rec, ControlMsg):
                    cols[role].append((rec.header_ns, rec.recv_ns, rec.mode))
        except LogBroken as exc:
            problems.append(Problem("unreadable", f"{exc.cause}; kept the messages before it", exc.after_recv_ns, None))
        # parts of the container read past (a corrupt chunk, a garbled summary): one row each
        problems.extend(Problem(d.reason, d.detail, d.first_ns, d.last_ns) for d in log.damage())
    for (role, reason), msgs in bad.items():
        span: list[int | None] = [m.recv_ns for m in msgs if 0 <= m.recv_ns < NS_LIMIT] or [None]
        problems.append(
            Problem(
                reason,
                f"{source}: {len(msgs)} message(s) of {topics[role]} skipped, first: {msgs[0].cause}",
                span[0],
                span[-1],
            )
        )
    problems += screen_stamps(cols, topics, _clock_of(cols), source)
    problems += screen_gps(cols, topics, _clock_of(cols), source)
    return _assemble(cols, topics, ds, source, robot_instance, source_sha256, problems)


def _clock_of(cols: dict[str, list]) -> str:
    """The log's clock from its image and odometry header stamps (see ``pick_clock``)."""
    return pick_clock(*(np.array([r[0] for r in cols[role]], dtype=np.int64) for role in ("image", "odom")))


def _window(times: np.ndarray) -> tuple[float, float]:
    """[lo, hi] of plausible times on one clock, from all the log's times on it (module docstring)."""
    q25, med, q75 = np.percentile(times.astype(np.float64), [25, 50, 75])
    margin = max(float(ABSURD_MARGIN_NS), ABSURD_IQR_FACTOR * (q75 - q25))
    return med - margin, med + margin


def _outside(times: np.ndarray, window: tuple[float, float]) -> np.ndarray:
    t = times.astype(np.float64)  # float64 is ~256 ns coarse here: nothing next to a 24 h margin
    return (t < window[0]) | (t > window[1])


def _utc(ns: int) -> str:
    """A time for a detail: ISO UTC to the second."""
    return (EPOCH + timedelta(seconds=ns // NS)).strftime("%Y-%m-%dT%H:%M:%SZ")


def screen_stamps(cols: dict[str, list], topics: dict[str, str], clock: str, source: str) -> list[Problem]:
    """Drop (in place) every message of ``cols`` whose receive time, or header stamp on the header
    clock, is absurd for this log (module docstring); one ``absurd_stamp`` problem per topic."""
    stamped = {role: _int_columns(rows, 2) for role, rows in cols.items() if rows}
    if not stamped:
        return []
    recv_win = _window(np.concatenate([recv for _, recv in stamped.values()]))
    heads = np.concatenate([head[head != 0] for head, _ in stamped.values()])
    head_win = _window(heads) if clock == "header" and len(heads) else None
    problems = []
    for role, (head, recv) in stamped.items():
        bad = (recv < 0) | _outside(recv, recv_win)
        if head_win is not None:
            bad |= (head != 0) & ((head < 0) | _outside(head, head_win))
        if not bad.any():
            continue
        k = int(np.argmax(bad))
        h, r = int(head[k]), int(recv[k])
        problems.append(
            Problem(
                "absurd_stamp",
                f"{source}: {int(bad.sum())} message(s) of {topics[role]} skipped, their time is absurd for this log "
                f"(more than {ABSURD_MARGIN_NS // (3600 * NS)} h or {ABSURD_IQR_FACTOR:g} interquartile ranges from "
                f"its median), first: header stamp {h} ({_utc(h)}), receive time {r} ({_utc(r)})",
            )
        )
        cols[role] = [row for row, b in zip(cols[role], bad.tolist()) if not b]
    return problems


def screen_gps(cols: dict[str, list], topics: dict[str, str], clock: str, source: str) -> list[Problem]:
    """Drop (in place) GPS fixes (status >= 0) whose latitude or longitude is non-finite or out of
    range; one ``bad_gps_fix`` problem counting them, spanning their stamps."""
    rows = cols["gps"]
    if not rows:
        return []
    g = np.array([r[2:] for r in rows], dtype=np.float64)
    lat, lon, status = g[:, 0], g[:, 1], g[:, 2]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0)
    bad = (status >= 0) & ~valid
    if not bad.any():
        return []
    head, recv = _int_columns(rows, 2)
    st = stamp_on(clock, head, recv)[bad]
    k = int(np.argmax(bad))
    problem = Problem(
        "bad_gps_fix",
        f"{source}: {int(bad.sum())} fix(es) of {topics['gps']} dropped, latitude or longitude non-finite or out "
        f"of range (not |lat| <= 90, |lon| <= 180), first: lat {float(lat[k])!r}, lon {float(lon[k])!r}",
        int(st.min()),
        int(st.max()),
    )
    cols["gps"] = [row for row, b in zip(rows, bad.tolist()) if not b]
    return [problem]


def _int_columns(rows: list[tuple], n: int) -> list[np.ndarray]:
    """The first ``n`` columns of ``rows`` as exact int64 arrays (stamps do not fit float64)."""
    return [np.array([r[k] for r in rows], dtype=np.int64) for k in range(n)]


def derived_velocities(
    t_ns: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(forward m/s, yaw rad/s) per pose from finite, distinct-stamp poses; NaN where none apply."""
    v, w = np.full(len(t_ns), np.nan), np.full(len(t_ns), np.nan)
    ok = np.flatnonzero(np.isfinite(x_m) & np.isfinite(y_m) & np.isfinite(yaw_rad))
    order = ok[np.argsort(t_ns[ok], kind="stable")]
    _, first = np.unique(t_ns[order], return_index=True)
    order = order[first]
    if len(order) < 2:
        return v, w
    t_s = (t_ns[order] - t_ns[order[0]]) / 1e9
    yaw = np.unwrap(yaw_rad[order])
    dx, dy = np.gradient(x_m[order], t_s), np.gradient(y_m[order], t_s)
    v[order] = dx * np.cos(yaw) + dy * np.sin(yaw)
    w[order] = np.gradient(yaw, t_s)
    return v, w


def _assemble(cols, topics, ds, source, robot_instance, source_sha256, problems) -> RawLog:
    for role, name in (("image", "image"), ("odom", "odometry")):
        if not cols[role]:
            raise LogError("missing_topic", f"{source}: {name} topic {topics[role]} has no messages")
    img_head, img_recv, img_index = _int_columns(cols["image"], 3)
    odo_head, odo_recv = _int_columns(cols["odom"], 2)
    odo = np.array([r[2:] for r in cols["odom"]], dtype=np.float64)
    clock = pick_clock(img_head, odo_head)
    odo_st = stamp_on(clock, odo_head, odo_recv)
    v, w = odo[:, 3], odo[:, 4]
    if ds.heading == "travel":  # the pose turns with the head: heading and twist from the track
        odo[:, 2] = travel_heading(odo_st, odo[:, 0], odo[:, 1], odo[:, 2])
        v, w = derived_velocities(odo_st, odo[:, 0], odo[:, 1], odo[:, 2])
    elif np.isnan(v).all() and np.isnan(w).all():  # the message type carries no twist
        v, w = derived_velocities(odo_st, odo[:, 0], odo[:, 1], odo[:, 2])
    gps = control = None
    if cols["gps"]:
        head, recv = _int_columns(cols["gps"], 2)
        g = np.array([r[2:] for r in cols["gps"]], dtype=np.float64)
        gps = GpsStream(stamp_on(clock, head, recv), g[:, 0], g[:, 1], g[:, 2].astype(np.int8))
    if cols["control_mode"]:
        head, recv = _int_columns(cols["control_mode"], 2)
        control = ControlStream(
            stamp_on(clock, head, recv), np.array([r[2] for r in cols["control_mode"]], dtype=np.int8)
        )
    return RawLog(
        source=source,
        dataset=ds.name,
        robot_instance=robot_instance,
        source_sha256=source_sha256,
        stamp_source=clock,
        odom=PoseStream(odo_st, odo[:, 0], odo[:, 1], odo[:, 2], v, w),
        frames=FrameStream(stamp_on(clock, img_head, img_recv), img_index, topics["image"]),
        gps=gps,
        control=control,
        topics=dict(topics),
        problems=problems,
    )
