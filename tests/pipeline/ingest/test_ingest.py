"""Ingest against ground truth, and every fault kind quarantined without touching other inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.ingest.run import ingest_sources
from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.sources import SourceRef
from fleetdata.schemas.validate import validate_parquet
from tests.builds import sample_refs, source, source_ref, write_spec
from tests.faults import rewrite_ros1, truncate

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
JACKAL = "scand/jackal_000.bag"
ODOM = "/jackal_velocity_controller/odom"
IMAGE = "/camera/rgb/image_raw/compressed"


@pytest.fixture(scope="module")
def clean_build(sample_dir: Path, tmp_path_factory) -> tuple[Path, list[SourceRef]]:
    out = tmp_path_factory.mktemp("ingest")
    refs = sample_refs(sample_dir)
    ingest_sources(refs, DATASETS, EMBODIMENTS, out, progress=False)
    return out, refs


def test_every_source_kind_ingests_and_matches_ground_truth(clean_build, sample_dir: Path, sample_manifest):
    out, refs = clean_build
    episodes = pq.read_table(out / "episodes.parquet").to_pylist()
    assert validate_parquet(out / "episodes.parquet", "episodes") == len(episodes)
    assert {e["dataset"] for e in episodes} == {"fleet", "scand_jackal", "scand_spot", "sacson"}
    assert pq.read_table(out / "quarantine.parquet").num_rows == 0
    names = {log["path"]: log["name"] for log in sample_manifest["logs"]}
    for ep in episodes:
        validate_parquet(out / "timeline" / f"{ep['episode_id']}.parquet", "timeline")
        tl = pq.read_table(out / "timeline" / f"{ep['episode_id']}.parquet")
        t = tl["t_ns"].to_numpy()
        assert np.all(np.diff(t) == 50_000_000), "ticks are exactly 50 ms apart"
        truth = load_true_poses(sample_dir / "truth" / f"{names[ep['source']]}.poses.parquet")
        x, y, yaw = truth.at(t)
        assert np.abs(tl["x_m"].to_numpy() - x).max() < 0.01
        assert np.abs(tl["y_m"].to_numpy() - y).max() < 0.01
        # Both yaws are continuous; they may differ by a whole number of turns (the start heading).
        d = tl["yaw_rad"].to_numpy() - yaw
        turns = np.round(d / (2 * np.pi))
        assert np.all(turns == turns[0]) and np.degrees(np.abs(d - 2 * np.pi * turns)).max() < 0.1
        # Frame pointers: the pointed frame's stamp is the truth's camera stamp nearest the tick.
        meta = json.loads((sample_dir / "truth" / f"{names[ep['source']]}.json").read_text())
        cam = np.array(meta["camera"]["stamp_ns"])
        fi = tl["frame_index"].to_numpy()
        ok = fi >= 0
        assert ok.mean() > 0.97
        assert np.array_equal(cam[fi[ok]] - t[ok], tl["frame_offset_ns"].to_numpy()[ok])
        assert np.abs(tl["frame_offset_ns"].to_numpy()).max() <= ep["frame_tolerance_ns"]
        if ep["dataset"] == "fleet":
            assert ep["has_gps"] and ep["has_control_mode"] and ep["has_plan"]
            modes = tl["control_mode"].to_numpy()
            assert set(np.unique(modes)) <= {0, 1} and (modes == 1).any()


def test_a_20hz_camera_gets_ticks_on_its_frames(clean_build):
    """The tick grid of a 20 Hz camera is phase-aligned to it: a tick sits on a frame up to the
    stamp jitter (1 ms sigma in the sample fleet data), not up to half a frame period off."""
    out, _ = clean_build
    for ep in pq.read_table(out / "episodes.parquet").to_pylist():
        tl = pq.read_table(out / "timeline" / f"{ep['episode_id']}.parquet")
        offset_ms = np.abs(tl["frame_offset_ns"].to_numpy()[tl["valid"].to_numpy()]) / 1e6
        if ep["dataset"] == "fleet":
            assert np.median(offset_ms) <= 2.0
        else:  # 10 and 15 Hz cameras: nearest frame within half their period plus jitter
            assert offset_ms.max() <= ep["frame_tolerance_ns"] / 1e6


def _summary_by_source(out: Path) -> dict[str, list[dict]]:
    rows = pq.read_table(out / "quarantine.parquet").to_pylist()
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(r["source"], []).append(r)
    return by


def _shift_stamp(msg, delta_ns: int):
    st = msg.header.stamp
    total = st.sec * 1_000_000_000 + st.nanosec + delta_ns
    msg.header.stamp = type(st)(sec=total // 1_000_000_000, nanosec=total % 1_000_000_000)
    return msg


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _make_faults(sample_dir: Path, root: Path) -> dict[str, tuple[str, str]]:
    """Broken copies of the Jackal bag: name -> (expected reason, dataset)."""
    src = sample_dir / JACKAL
    t0 = None
    with_stamp = {}

    def first_stamp(topic, recv, msg):
        nonlocal t0
        t0 = t0 or _stamp(msg)
        return [(recv, msg)]

    rewrite_ros1(src, root / "copy.bag", first_stamp)
    (root / "copy.bag").unlink()
    truncate(src, root / "truncated.bag", 0.6)
    truncate(src, root / "cut_mid_chunk.bag", 0.2)
    rewrite_ros1(src, root / "no_image.bag", lambda t, r, m: [(r, m)], drop_topics=(IMAGE,))

    def nan_odom(topic, recv, msg):
        if topic == ODOM and 5e9 < _stamp(msg) - t0 < 5.1e9:
            msg.pose.pose.position.x = float("nan")
        return [(recv, msg)]

    def out_of_order(topic, recv, msg):
        if topic == ODOM and 6e9 < _stamp(msg) - t0 < 6.05e9:
            msg = _shift_stamp(msg, 30_000_000)
        return [(recv, msg)]

    def duplicate(topic, recv, msg):
        if topic == ODOM and 7e9 < _stamp(msg) - t0 < 7.1e9:
            return [(recv, msg), (recv + 1, msg)]
        return [(recv, msg)]

    def dropout(topic, recv, msg):
        if topic == IMAGE and 8e9 < _stamp(msg) - t0 < 10e9:
            return []
        return [(recv, msg)]

    def teleport(topic, recv, msg):
        if topic == ODOM and _stamp(msg) - t0 > 9e9:
            msg.pose.pose.position.x += 5.0
        return [(recv, msg)]

    for name, edit in [
        ("nan.bag", nan_odom),
        ("order.bag", out_of_order),
        ("dup.bag", duplicate),
        ("dropout.bag", dropout),
        ("teleport.bag", teleport),
    ]:
        rewrite_ros1(src, root / name, edit)
    with_stamp.update(
        {
            "truncated.bag": "unreadable",
            "cut_mid_chunk.bag": "unreadable",
            "no_image.bag": "missing_topic",
            "nan.bag": "nan_pose",
            "order.bag": "stamp_order",
            "dup.bag": "stamp_order",
            "dropout.bag": "camera_gap",
            "teleport.bag": "teleport",
        }
    )
    return with_stamp


def _wrong_schema_mcap(sample_dir: Path, dst: Path) -> None:
    """A fleet segment whose /odom channel carries geometry_msgs/PointStamped (no pose type the log layer reads)."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    from fleetdata.pipeline.sample_data.messages import ros2_typestore

    store = ros2_typestore()
    seg = sorted((sample_dir / "fleet").glob("*/*"))[0]
    with Reader(seg) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for c in reader.connections:
            msgtype = "geometry_msgs/msg/PointStamped" if c.topic == "/odom" else c.msgtype
            conns[c.id] = (writer.add_connection(c.topic, msgtype, typestore=store), msgtype, c.msgtype)
        for c, recv, raw in reader.messages():
            out, msgtype, orig = conns[c.id]
            msg = store.deserialize_cdr(raw, orig)
            if msgtype != orig:
                msg = store.types[msgtype](header=msg.header, point=msg.pose.pose.position)
            writer.write(out, recv, store.serialize_cdr(msg, msgtype))


def test_faults_are_quarantined_and_other_inputs_unchanged(clean_build, sample_dir: Path, tmp_path: Path):
    clean_out, refs = clean_build
    broken = tmp_path / "broken"
    broken.mkdir()
    expected = _make_faults(sample_dir, broken)
    cal = sample_dir / "calibration" / "jackal-01.json"
    fault_refs = [SourceRef(broken / name, f"broken/{name}", "scand_jackal", "jackal-01", cal) for name in expected]
    fault_refs.append(
        SourceRef(
            sample_dir / JACKAL,
            "broken/no_calibration.bag",
            "scand_jackal",
            "jackal-99",
            sample_dir / "calibration" / "jackal-99.json",
        )
    )
    expected["no_calibration.bag"] = "missing_calibration"
    _wrong_schema_mcap(sample_dir, broken / "wrong_schema")
    seg_robot = sorted((sample_dir / "fleet").glob("*/*"))[0].parent.name
    fault_refs.append(
        SourceRef(
            broken / "wrong_schema",
            "broken/wrong_schema",
            "fleet",
            seg_robot,
            sample_dir / "calibration" / f"{seg_robot}.json",
        )
    )
    expected["wrong_schema"] = "wrong_schema"

    out = tmp_path / "out"
    ingest_sources(refs + fault_refs, DATASETS, EMBODIMENTS, out, progress=False)
    quarantine = _summary_by_source(out)
    for name, reason in expected.items():
        rows = quarantine.get(f"broken/{name}", [])
        assert reason in {r["reason"] for r in rows}, f"{name}: expected {reason}, got {rows}"
        assert all(f"broken/{name}" in r["detail"] for r in rows), "details name the file"
    # Recoverable faults still yield episodes; the dropout and the teleport split the log in two.
    episodes = pq.read_table(out / "episodes.parquet").to_pylist()
    per_source = {}
    for e in episodes:
        per_source[e["source"]] = per_source.get(e["source"], 0) + 1
    # A truncated bag keeps the messages of its readable chunks (read without the index); the one
    # cut at 20% keeps too little for an episode.
    for name in ("nan.bag", "order.bag", "dup.bag", "truncated.bag"):
        assert per_source.get(f"broken/{name}", 0) >= 1
    assert per_source["broken/dropout.bag"] == 2 and per_source["broken/teleport.bag"] == 2
    for name in ("no_image.bag", "no_calibration.bag", "wrong_schema"):
        assert f"broken/{name}" not in per_source
    # The good sources come out exactly as in the clean build.
    clean = pq.read_table(clean_out / "episodes.parquet")
    good = [e for e in episodes if not e["source"].startswith("broken/")]
    assert good == clean.to_pylist()
    for e in good:
        a = (clean_out / "timeline" / f"{e['episode_id']}.parquet").read_bytes()
        assert a == (out / "timeline" / f"{e['episode_id']}.parquet").read_bytes()


def test_nan_out_of_order_and_duplicate_odometry_keep_poses_exact(sample_dir: Path, tmp_path: Path, sample_manifest):
    faults = tmp_path / "f"
    faults.mkdir()
    _make_faults(sample_dir, faults)
    truth = load_true_poses(sample_dir / "truth" / "jackal_000.poses.parquet")
    cal = sample_dir / "calibration" / "jackal-01.json"
    for name in ("nan.bag", "dup.bag"):
        result = ingest_log(SourceRef(faults / name, name, "scand_jackal", "jackal-01", cal), DATASETS, EMBODIMENTS)
        for tl in result.timelines.values():
            x, y, _ = truth.at(tl["t_ns"].to_numpy())
            assert np.abs(tl["x_m"].to_numpy() - x).max() < 0.01 and np.abs(tl["y_m"].to_numpy() - y).max() < 0.01


def test_episode_ids_do_not_depend_on_where_the_data_lives(sample_dir: Path, tmp_path: Path):
    moved = tmp_path / "elsewhere"
    shutil.copytree(sample_dir / "scand", moved / "scand")
    shutil.copytree(sample_dir / "calibration", moved / "calibration")
    a = ingest_log(source_ref(sample_dir, JACKAL), DATASETS, EMBODIMENTS)
    b = ingest_log(source_ref(moved, JACKAL), DATASETS, EMBODIMENTS)
    assert a.episodes.equals(b.episodes)


def test_a_source_whose_paths_are_strings_ingests_as_with_paths(sample_dir: Path):
    # SourceRef allows str paths (a spec's URL roots give them); a local one reads the same log.
    cal = sample_dir / "calibration" / "jackal-01.json"
    a = ingest_log(SourceRef(sample_dir / JACKAL, JACKAL, "scand_jackal", "jackal-01", cal), DATASETS, EMBODIMENTS)
    b = ingest_log(
        SourceRef(str(sample_dir / JACKAL), JACKAL, "scand_jackal", "jackal-01", str(cal)), DATASETS, EMBODIMENTS
    )
    assert a.episodes.num_rows > 0 and a.episodes.equals(b.episodes)
    assert a.quarantine.equals(b.quarantine)


def test_a_bag_larger_than_the_memory_limit_is_streamed(sample_dir: Path, tmp_path: Path):
    """Ingest keeps at most a chunk in memory: a 120 MB bag ingests with a 40 MB allocation peak."""
    import tracemalloc

    from rosbags.rosbag1 import Writer

    from fleetdata.pipeline.sample_data import messages as m

    store = m.ros1_typestore()
    big = tmp_path / "big.bag"
    payload = np.random.default_rng(0).integers(0, 255, 500_000, dtype=np.uint8).tobytes()
    t0 = 1_600_000_000_000_000_000
    with Writer(big) as w:
        c_img = w.add_connection(IMAGE, m.COMPRESSED_IMAGE, typestore=store)
        c_odom = w.add_connection(ODOM, m.ODOMETRY, typestore=store)
        for k in range(240 * 5):
            t = t0 + k * 10_000_000
            w.write(c_odom, t, store.serialize_ros1(m.odometry(store, t, k, 0.01 * k, 0.0, 0.0, 1.0, 0.0), m.ODOMETRY))
            if k % 5 == 0:
                msg = m.compressed_image(store, t, k, "camera", payload, "jpeg")
                w.write(c_img, t, store.serialize_ros1(msg, m.COMPRESSED_IMAGE))
    limit = 40 * 2**20
    assert big.stat().st_size > 2.5 * limit
    tracemalloc.start()
    result = ingest_log(
        SourceRef(big, "big.bag", "scand_jackal", "jackal-01", sample_dir / "calibration" / "jackal-01.json"),
        DATASETS,
        EMBODIMENTS,
    )
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert result.summary["episodes"] == 1 and result.summary["ticks"] > 200
    assert peak < limit, f"peak {peak / 2**20:.1f} MiB"


def test_cli_ingest_prints_summary_and_strict_fails_on_quarantine(sample_dir: Path, tmp_path: Path):
    import subprocess
    import sys

    broken = tmp_path / "root"
    (broken / "scand").mkdir(parents=True)
    truncate(sample_dir / JACKAL, broken / "scand/jackal_000.bag", 0.5)
    shutil.copytree(sample_dir / "calibration", broken / "calibration")
    sources = [source("scand_spot", sample_dir), source("scand_jackal", broken, glob="scand/*.bag")]
    spec = write_spec(tmp_path, name="s", sources=sources)

    def run(*extra):
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "fleetdata.cli",
                "ingest",
                str(spec),
                "--out",
                str(tmp_path / "out"),
                "--quiet",
                *extra,
            ],
            capture_output=True,
            text=True,
        )

    relaxed = run()
    assert relaxed.returncode == 0, relaxed.stderr
    assert "scand_spot" in relaxed.stdout and "1 quarantine row(s)" in relaxed.stdout
    assert run("--strict").returncode == 1
