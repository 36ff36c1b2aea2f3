"""A reusable corpus of damaged logs: named broken copies of small valid sample logs, each with the
quarantine reason a build must give for it (``schemas.tables.QUARANTINE_REASONS``).

``make_corpus(sample_dir, gnm_dir, root)`` writes every damaged input under ``root`` in groups, one
folder per (dataset, robot instance) so that one build spec (:func:`corpus_sources`) covers them all:

==================  ==============  ===============  ==========================================
folder              dataset         robot instance   from
==================  ==============  ===============  ==========================================
``bad_jackal/``     scand_jackal    jackal-01        ``scand/jackal_000.bag``
``bad_nocal/``      scand_jackal    jackal-99        (no calibration file)
``bad_bincal/``     scand_jackal    jackal-bin       binary calibration
``bad_jsoncal/``    scand_jackal    jackal-json      malformed calibration JSON
``bad_sizecal/``    scand_jackal    jackal-size      calibration for another image size
``bad_sacson/``     sacson          sacson-01        ``sacson/sacson_000.bag``
``bad_fleet/R/``    fleet           R (``{parent}``) the first ``fleet/*/*`` segment
``bad_gnm/``        gnm_processed   gnm-01           a GNM folder
==================  ==============  ===============  ==========================================

Each fault is ``Fault(path, reason)``: ``path`` relative to ``root`` (the quarantine row's
``source``), ``reason`` the reason its rows must include.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from rosbags.rosbag2 import Reader as Ros2Reader
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from fleetdata.dags.manifest import validate_build
from fleetdata.pipeline.sample_data.messages import ros1_typestore, ros2_typestore
from tests.builds import ALL_TRAIN_K8, source
from tests.faults import keyframe_messages, rewrite_ros1, truncate

JACKAL, SACSON = "scand/jackal_000.bag", "sacson/sacson_000.bag"
J_ODOM, J_IMAGE = "/jackal_velocity_controller/odom", "/camera/rgb/image_raw/compressed"
J_RAW = "/camera/rgb/image_raw"
S_IMAGE = "/fisheye_image/compressed"
F_VIDEO, F_ODOM = "/camera/front/h264", "/odom"


@dataclass(frozen=True)
class Fault:
    path: str  # relative to the corpus root: the quarantine rows' source
    reason: str  # a reason its rows must include


# (folder glob, dataset, robot instance template): the build sources of the corpus
GROUPS = [
    ("bad_jackal/*", "scand_jackal", "jackal-01"),
    ("bad_nocal/*", "scand_jackal", "jackal-99"),
    ("bad_bincal/*", "scand_jackal", "jackal-bin"),
    ("bad_jsoncal/*", "scand_jackal", "jackal-json"),
    ("bad_sizecal/*", "scand_jackal", "jackal-size"),
    ("bad_sacson/*", "sacson", "sacson-01"),
    ("bad_fleet/*/*", "fleet", "{parent}"),
    ("bad_gnm/*", "gnm_processed", "gnm-01"),
]


def corpus_sources(root: Path) -> list[dict]:
    """Build-spec sources covering every group of a corpus written under ``root``."""
    cal = "calibration/{robot_instance}.json"
    return [source(ds, root, glob=glob, robot_instance=robot, calibration=cal) for glob, ds, robot in GROUPS]


# ---------------------------------------------------------------------------------------- helpers


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _shift_stamp(msg, delta_ns: int):
    """The message with its header stamp moved by ``delta_ns``."""
    st = msg.header.stamp
    total = _stamp(msg) + delta_ns
    msg.header.stamp = type(st)(sec=total // 1_000_000_000, nanosec=total % 1_000_000_000)
    return msg


def _first_stamp(bag: Path, topic: str) -> int:
    """The first header stamp on ``topic`` (edits are placed relative to it)."""
    found: list[int] = []

    def edit(t, recv, msg):
        if t == topic and not found:
            found.append(_stamp(msg))
        return []

    rewrite_ros1(bag, bag.with_suffix(".probe"), edit)
    bag.with_suffix(".probe").unlink()
    return found[0]


def _with_data(msg, data: bytes):
    return dataclasses.replace(msg, data=np.frombuffer(data, np.uint8))


def zero_range(src: Path, dst: Path, at: float, n: int) -> None:
    """A copy with ``n`` bytes zeroed at fraction ``at`` of the file (a bad disk block)."""
    data = bytearray(src.read_bytes())
    k = int(len(data) * at)
    data[k : k + n] = bytes(min(n, len(data) - k))
    dst.write_bytes(bytes(data))


def rewrite_raw_ros1(src: Path, dst: Path, edit: Callable[[str, int, bytes], bytes | None]) -> None:
    """Copy a ROS1 bag record by record; ``edit(topic, recv, raw)`` returns the raw bytes to write
    (possibly not a valid message) or None to drop it."""
    from rosbags.rosbag1 import Reader, Writer

    store = ros1_typestore()
    with Reader(src) as reader, Writer(dst) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        for c, recv, raw in reader.messages():
            out = edit(c.topic, recv, bytes(raw))
            if out is not None:
                writer.write(conns[c.id], recv, out)


def rewrite_mcap(src: Path, dst: Path, edit: Callable, retype: dict[str, str] | None = None) -> None:
    """Copy a rosbag2 MCAP log; ``edit(topic, index_on_topic, recv, msg)`` returns a list of
    (recv, msg or raw bytes) to write. ``retype`` maps a topic to another message type (the edit
    then builds messages of it)."""
    store, retype = ros2_typestore(), retype or {}
    with Ros2Reader(src) as reader, Ros2Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for c in reader.connections:
            msgtype = retype.get(c.topic, c.msgtype)
            conns[c.id] = (writer.add_connection(c.topic, msgtype, typestore=store), msgtype)
        counts: dict[str, int] = {}
        for c, recv, raw in reader.messages():
            out, msgtype = conns[c.id]
            i = counts[c.topic] = counts.get(c.topic, -1) + 1
            for t, m in edit(c.topic, i, recv, store.deserialize_cdr(raw, c.msgtype)):
                writer.write(out, t, m if isinstance(m, bytes) else store.serialize_cdr(m, msgtype))


def _raw_image_bag(src: Path, dst: Path, encoding: str) -> None:
    """The Jackal bag with its JPEGs re-published as sensor_msgs/Image in ``encoding`` on the raw
    topic (payload: the right byte count for 3 bytes a pixel, so only the encoding is wrong)."""
    import cv2
    from rosbags.rosbag1 import Reader, Writer

    store = ros1_typestore()
    image_cls = store.types["sensor_msgs/msg/Image"]
    with Reader(src) as reader, Writer(dst) as writer:
        out = {}
        for c in reader.connections:
            if c.topic == J_IMAGE:
                out[c.id] = (
                    writer.add_connection(J_RAW, "sensor_msgs/msg/Image", typestore=store),
                    "sensor_msgs/msg/Image",
                )
            else:
                out[c.id] = (writer.add_connection(c.topic, c.msgtype, typestore=store), c.msgtype)
        for c, recv, raw in reader.messages():
            conn, msgtype = out[c.id]
            msg = store.deserialize_ros1(raw, c.msgtype)
            if c.topic == J_IMAGE:
                bgr = cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR)
                h, w = bgr.shape[:2]
                msg = image_cls(
                    header=msg.header,
                    height=h,
                    width=w,
                    encoding=encoding,
                    is_bigendian=0,
                    step=w * 3,
                    data=bgr.ravel(),
                )
            writer.write(conn, recv, store.serialize_ros1(msg, msgtype))


# ---------------------------------------------------------------------------------------- groups


def _file_faults(src: Path, d: Path, prefix: str) -> list[Fault]:
    """Damage to the bytes of a file, no message parsed: truncations, zeroed block, wrong magic, empty."""
    d.mkdir(parents=True, exist_ok=True)
    truncate(src, d / "truncated_50.bag", 0.5)
    truncate(src, d / "truncated_90.bag", 0.9)
    zero_range(src, d / "zeroed_block.bag", 0.4, 4096)
    data = src.read_bytes()
    (d / "wrong_magic.bag").write_bytes(b"#NOTBAG V9.9\n" + data[13:])
    (d / "empty.bag").write_bytes(b"")
    names = {
        "truncated_50.bag": "unreadable",
        "truncated_90.bag": "unreadable",
        "zeroed_block.bag": "unreadable",
        "wrong_magic.bag": "unreadable",
        "empty.bag": "unreadable",
    }
    return [Fault(f"{prefix}/{n}", r) for n, r in names.items()]


def _jackal_faults(sample: Path, root: Path) -> list[Fault]:
    """Broken copies of the Jackal bag (ROS1, JPEG, Odometry)."""
    src, d = sample / JACKAL, root / "bad_jackal"
    faults = _file_faults(src, d, "bad_jackal")
    t0 = _first_stamp(src, J_ODOM)
    rel = lambda msg: _stamp(msg) - t0  # noqa: E731

    def at(lo_s: float, hi_s: float, topic: str, change: Callable) -> Callable:
        """An edit applying ``change(recv, msg) -> [(recv, msg)]`` to ``topic`` messages in [lo, hi) s."""

        def edit(t, recv, msg):
            return change(recv, msg) if t == topic and lo_s * 1e9 <= rel(msg) < hi_s * 1e9 else [(recv, msg)]

        return edit

    def nan_pose(recv, msg):
        msg.pose.pose.position.x = float("nan")
        return [(recv, msg)]

    def all_nan(t, recv, msg):
        if t == J_ODOM:
            msg.pose.pose.position.x = msg.pose.pose.position.y = float("nan")
        return [(recv, msg)]

    def teleport(recv, msg):
        msg.pose.pose.position.x += 5.0
        return [(recv, msg)]

    def jpeg(i_want: set[int], change: Callable[[bytes], bytes]) -> Callable:
        """An edit changing the payload of the image messages with those indices."""
        index = [0]

        def edit(t, recv, msg):
            if t == J_IMAGE:
                index[0] += 1
                if index[0] - 1 in i_want:
                    msg = _with_data(msg, change(bytes(msg.data)))
            return [(recv, msg)]

        return edit

    def stray_marker(data: bytes) -> bytes:
        mid = len(data) // 2
        return data[:mid] + b"\xff\xd5" + data[mid + 2 :]

    edits = {
        "nan_poses.bag": (at(5.0, 5.1, J_ODOM, nan_pose), "nan_pose"),
        "all_nan_odom.bag": (all_nan, "nan_pose"),
        "out_of_order.bag": (at(6.0, 6.05, J_ODOM, lambda r, m: [(r, _shift_stamp(m, 30_000_000))]), "stamp_order"),
        "duplicated.bag": (at(7.0, 7.1, J_ODOM, lambda r, m: [(r, m), (r + 1, m)]), "stamp_order"),
        "clock_jump_back.bag": (
            at(8.0, 30.0, J_ODOM, lambda r, m: [(r, _shift_stamp(m, -3_000_000_000))]),
            "clock_jump",
        ),
        "teleport.bag": (at(9.0, 30.0, J_ODOM, teleport), "teleport"),
        "camera_dropout.bag": (at(8.0, 10.0, J_IMAGE, lambda r, m: []), "camera_gap"),
        "jpeg_truncated.bag": (jpeg({30}, lambda b: b[: len(b) // 2]), "corrupt_frame"),
        "jpeg_stray_marker.bag": (jpeg({45}, stray_marker), "corrupt_frame"),
        "not_an_image.bag": (jpeg({60}, lambda b: b"not an image at all"), "corrupt_frame"),
    }
    for name, (edit, reason) in edits.items():
        rewrite_ros1(src, d / name, edit)
        faults.append(Fault(f"bad_jackal/{name}", reason))
    faults += _jackal_message_faults(src, d)
    faults += _odd_files(src, d)
    return faults


def _jackal_message_faults(src: Path, d: Path) -> list[Fault]:
    """One message that does not deserialise, a wrong raw encoding, a missing topic."""
    seen: dict[str, int] = {}

    def one_bad(topic: str) -> Callable:
        def edit(t, recv, raw):
            seen[t] = seen.get(t, 0) + 1
            return b"\x01\x02garbage" if t == topic and seen[t] == 100 else raw

        return edit

    rewrite_raw_ros1(src, d / "undecodable_odom.bag", one_bad(J_ODOM))
    seen.clear()
    rewrite_raw_ros1(src, d / "undecodable_image.bag", one_bad(J_IMAGE))
    _raw_image_bag(src, d / "raw_32fc3.bag", "32FC3")
    rewrite_ros1(src, d / "no_image_topic.bag", lambda t, r, m: [(r, m)], drop_topics=(J_IMAGE,))
    return [
        Fault("bad_jackal/undecodable_odom.bag", "undecodable_message"),
        Fault("bad_jackal/undecodable_image.bag", "undecodable_message"),
        Fault("bad_jackal/raw_32fc3.bag", "unsupported_encoding"),
        Fault("bad_jackal/no_image_topic.bag", "missing_topic"),
    ]


def _odd_files(src: Path, d: Path) -> list[Fault]:
    """Odd directory entries: a broken symlink, a folder where a bag should be, a non-UTF-8 name
    (whose file is damaged, so it must be named in its escaped form)."""
    os.symlink("nowhere/gone.bag", d / "broken_link.bag")
    (d / "folder.bag").mkdir()
    with open(os.path.join(os.fsencode(d), b"latin1_\xe9.bag"), "wb") as fh:
        fh.write(src.read_bytes()[: len(src.read_bytes()) // 2])
    return [
        Fault("bad_jackal/broken_link.bag", "unreadable_file"),
        Fault("bad_jackal/folder.bag", "unreadable"),
        Fault("bad_jackal/latin1_\\xe9.bag", "unreadable"),
    ]


def _calibration_faults(sample: Path, root: Path) -> list[Fault]:
    """A healthy Jackal bag under robot instances whose calibration is missing or broken."""
    cal = root / "calibration"
    cal.mkdir(exist_ok=True)
    good = (sample / "calibration/jackal-01.json").read_text()
    (cal / "jackal-bin.json").write_bytes(bytes(range(256)) * 4)
    (cal / "jackal-json.json").write_text(good[: len(good) // 2])
    doc = json.loads(good)
    doc["camera"].update(width=doc["camera"]["width"] * 3, height=doc["camera"]["height"] * 2)  # another aspect
    (cal / "jackal-size.json").write_text(json.dumps(doc))
    out = []
    for folder, reason in [
        ("bad_nocal", "missing_calibration"),
        ("bad_bincal", "bad_calibration"),
        ("bad_jsoncal", "bad_calibration"),
        ("bad_sizecal", "bad_calibration"),
    ]:
        (root / folder).mkdir()
        shutil.copyfile(sample / JACKAL, root / folder / "jackal.bag")
        out.append(Fault(f"{folder}/jackal.bag", reason))
    return out


def _sacson_faults(sample: Path, root: Path) -> list[Fault]:
    """Broken copies of the SACSoN bag (dual fisheye)."""
    src, d = sample / SACSON, root / "bad_sacson"
    d.mkdir()
    truncate(src, d / "truncated_50.bag", 0.5)
    zero_range(src, d / "zeroed_block.bag", 0.6, 4096)
    rewrite_ros1(src, d / "no_image_topic.bag", lambda t, r, m: [(r, m)], drop_topics=(S_IMAGE,))
    faults = [Fault("bad_sacson/truncated_50.bag", "unreadable"), Fault("bad_sacson/zeroed_block.bag", "unreadable")]
    return faults + [Fault("bad_sacson/no_image_topic.bag", "missing_topic")]


def _fleet_faults(sample: Path, root: Path) -> list[Fault]:
    """Broken copies of a fleet rosbag2 MCAP segment (H.264 video)."""
    seg = sorted((sample / "fleet").glob("*/*"))[0]
    robot = seg.parent.name
    d = root / "bad_fleet" / robot
    d.mkdir(parents=True)
    keys = keyframe_messages(seg, F_VIDEO)
    bad = keys[0] + 5
    store = ros2_typestore()

    def video(change: Callable) -> Callable:
        def edit(topic, i, recv, msg):
            return change(i, recv, msg) if topic == F_VIDEO else [(recv, msg)]

        return edit

    def truncated_packet(i, recv, msg):
        return [(recv, _with_data(msg, bytes(msg.data)[: len(msg.data) // 3]) if i == bad else msg)]

    def garbled_packet(i, recv, msg):
        data = bytes(msg.data)
        return [(recv, _with_data(msg, data[:40] + bytes(b ^ 0x5A for b in data[40:])) if i == bad else msg)]

    def wrong_odom(topic, i, recv, msg):
        if topic == F_ODOM:
            msg = store.types["geometry_msgs/msg/PointStamped"](header=msg.header, point=msg.pose.pose.position)
        return [(recv, msg)]

    rewrite_mcap(seg, d / "h264_truncated", video(truncated_packet))
    rewrite_mcap(seg, d / "h264_garbled", video(garbled_packet))
    skip = keys[0] + 15
    rewrite_mcap(seg, d / "mid_gop_start", video(lambda i, r, m: [] if i < skip else [(r, m)]))
    rewrite_mcap(seg, d / "odom_wrong_type", wrong_odom, retype={F_ODOM: "geometry_msgs/msg/PointStamped"})
    rewrite_mcap(seg, d / "no_video_topic", lambda t, i, r, m: [] if t == F_VIDEO else [(r, m)])
    faults = [
        Fault(f"bad_fleet/{robot}/h264_truncated", "corrupt_frame"),
        Fault(f"bad_fleet/{robot}/h264_garbled", "corrupt_frame"),
        Fault(f"bad_fleet/{robot}/mid_gop_start", "no_keyframe_yet"),
        Fault(f"bad_fleet/{robot}/odom_wrong_type", "wrong_schema"),
        Fault(f"bad_fleet/{robot}/no_video_topic", "missing_topic"),
    ]
    faults += _fleet_file_faults(seg, d, f"bad_fleet/{robot}")
    return faults


def _fleet_file_faults(seg: Path, d: Path, prefix: str) -> list[Fault]:
    """A segment whose .mcap is cut mid-chunk, and one whose stamps overflow int64."""
    cut = d / "mcap_truncated"
    shutil.copytree(seg, cut)
    mcap = next(cut.glob("*.mcap"))
    truncate(next(seg.glob("*.mcap")), mcap, 0.5)

    def huge(topic, i, recv, msg):
        # a receive time past int64 (MCAP log times are uint64): that one message is skipped
        return [((1 << 63) + recv if topic == F_ODOM and i == 50 else recv, msg)]

    rewrite_mcap(seg, d / "stamp_beyond_int64", huge)
    return [
        Fault(f"{prefix}/mcap_truncated", "unreadable"),
        Fault(f"{prefix}/stamp_beyond_int64", "undecodable_message"),
    ]


def _gnm_faults(gnm: Path, root: Path) -> list[Fault]:
    """Broken copies of a GNM processed folder."""
    src = next(p for p in sorted((gnm / "gnm").iterdir()) if p.is_dir())
    d = root / "bad_gnm"
    d.mkdir()
    shutil.copytree(src, d / "corrupt_pickle")
    data = (src / "traj_data.pkl").read_bytes()
    (d / "corrupt_pickle/traj_data.pkl").write_bytes(data[: len(data) // 2])
    shutil.copytree(src, d / "corrupt_jpg")
    (d / "corrupt_jpg/10.jpg").write_bytes(b"\xff\xd8\xff\xe0 not the rest of a JPEG")
    shutil.copytree(src, d / "nan_positions")
    traj = pickle.loads(data)
    traj["position"] = np.array(traj["position"], dtype=float)
    traj["position"][20:24] = np.nan
    (d / "nan_positions/traj_data.pkl").write_bytes(pickle.dumps(traj))
    return [
        Fault("bad_gnm/corrupt_pickle", "unreadable"),
        Fault("bad_gnm/corrupt_jpg", "corrupt_frame"),
        Fault("bad_gnm/nan_positions", "nan_pose"),
    ]


def make_corpus(sample_dir: Path, gnm_dir: Path, root: Path) -> list[Fault]:
    """Write every damaged input under ``root`` (plus ``root/calibration``); return the faults."""
    root.mkdir(parents=True, exist_ok=True)
    shutil.copytree(sample_dir / "calibration", root / "calibration")
    faults = _jackal_faults(sample_dir, root)
    faults += _calibration_faults(sample_dir, root)
    faults += _sacson_faults(sample_dir, root)
    faults += _fleet_faults(sample_dir, root)
    faults += _gnm_faults(gnm_dir, root)
    return faults


def build_reasons(tiny_build, name: str, sources: list[dict]) -> tuple[Path, list[dict], dict[str, set[str]]]:
    """Build ``sources`` (every episode train, 8 anchors) as ``name`` with the ``tiny_build``
    fixture; checks that no task failed, the build validates and no quarantine row is
    ``task_failed``. Returns (the build, its quarantine rows, each source's set of reasons)."""
    _, out, report = tiny_build(name, sources=sources, params=ALL_TRAIN_K8)
    assert not report.failed, [r.error for r in report.failed]
    assert validate_build(out) == []
    rows = pq.read_table(out / "quarantine.parquet").to_pylist()
    assert "task_failed" not in {r["reason"] for r in rows}
    by_source: dict[str, set[str]] = {}
    for r in rows:
        by_source.setdefault(r["source"], set()).add(r["reason"])
    return out, rows, by_source
