"""Datasets and embodiments by config: registry layers from a build spec, and a new robot onboarded
by config alone (a Husky-style ROS1 log with GPS, built to shards, validated, edited incrementally)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer

from fleetdata.dags.manifest import validate_build
from fleetdata.dags.spec import SpecError, load_spec
from fleetdata.pipeline.sample_data.logs import enu_to_wgs84
from fleetdata.pipeline.sample_data.messages import NAV_SAT_FIX, nav_sat_fix, ros1_typestore
from fleetdata.schemas.registry import RegistryError, build_registry, packaged_registry
from tests.builds import ALL_TRAIN, source, write_spec

HUSKY_IMAGE, HUSKY_ODOM, HUSKY_GPS = "/camera/image_color/compressed", "/husky_velocity_controller/odom", "/fix"
HUSKY = {
    "id": 1000,
    "name": "husky",
    "description": "Clearpath Husky UGV",
    "max_speed_mps": 2.5,
    "max_yaw_rate_radps": 4.0,
}
HUSKY_DATASET = {
    "id": 1000,
    "adapter": "ros1_bag",
    "embodiment": "husky",
    "topics": {"image": [HUSKY_IMAGE], "odom": [HUSKY_ODOM], "gps": [HUSKY_GPS]},
    "camera": {
        "model": "pinhole_radtan",
        "rate_hz": 15,
        "encoding": "jpeg",
        "calibration": "per_instance",
        "view_hfov_deg": 60,
    },
    "normalization": {"quantile": 0.95, "scale_m": None},
}
LAT0, LON0 = 30.2862, -97.7394


def husky_bag(jackal_bag: Path, out: Path) -> None:
    """The sample Jackal bag as a Husky records it: its own topic names, plus a 5 Hz NavSatFix made
    from the true odometry (a local tangent plane at LAT0, LON0; east = odom x, north = odom y)."""
    store = ros1_typestore()
    rename = {"/camera/rgb/image_raw/compressed": HUSKY_IMAGE, "/jackal_velocity_controller/odom": HUSKY_ODOM}
    with Ros1Reader(jackal_bag) as reader, Ros1Writer(out) as writer:
        conns = {c.id: writer.add_connection(rename[c.topic], c.msgtype, typestore=store) for c in reader.connections}
        gps = writer.add_connection(HUSKY_GPS, NAV_SAT_FIX, typestore=store)
        n_odom = 0
        for c, recv, raw in reader.messages():
            writer.write(conns[c.id], recv, raw)
            if rename[c.topic] != HUSKY_ODOM:
                continue
            n_odom += 1
            if n_odom % 10:
                continue
            msg = store.deserialize_ros1(raw, c.msgtype)
            t_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            p = msg.pose.pose.position
            lat, lon = enu_to_wgs84(p.x, p.y, LAT0, LON0)
            fix = nav_sat_fix(store, t_ns, n_odom // 10, lat, lon, 0, 0.05)
            writer.write(gps, recv + 1, store.serialize_ros1(fix, NAV_SAT_FIX))


def _husky(sample_dir: Path, husky_root: Path, dataset: dict) -> dict:
    """Spec overrides: the Husky bags under ``husky_root`` as the inline dataset ``dataset`` (its
    embodiment HUSKY inline too) beside the sample's SCAND Jackal bags, every episode in train."""
    cal = "calibration/{robot_instance}.json"
    husky = source("husky_outdoor", husky_root, glob="*.bag", robot_instance="husky-01", calibration=cal)
    return {
        "name": "husky",
        "embodiments": [HUSKY],
        "datasets": {"husky_outdoor": dataset},
        "sources": [husky, source("scand_jackal", sample_dir)],
        "params": ALL_TRAIN,
    }


def test_a_new_robot_builds_to_shards_by_config_alone(sample_dir: Path, tmp_path: Path, tiny_build):
    husky_root = tmp_path / "husky"
    (husky_root / "calibration").mkdir(parents=True)
    husky_bag(sample_dir / "scand/jackal_000.bag", husky_root / "husky_000.bag")
    (husky_root / "calibration/husky-01.json").write_bytes((sample_dir / "calibration/jackal-01.json").read_bytes())
    out = tmp_path / "build"
    report = tiny_build(out=out, **_husky(sample_dir, husky_root, HUSKY_DATASET)).report
    assert not report.failed
    assert validate_build(out) == []
    episodes = pq.read_table(out / "episodes.parquet").to_pylist()
    husky = [e for e in episodes if e["dataset"] == "husky_outdoor"]
    assert husky and all(e["dataset_id"] == 1000 and e["embodiment_id"] == 1000 and e["has_gps"] for e in husky)
    samples = pq.read_table(out / f"samples/{husky[0]['episode_id']}.parquet").to_pylist()
    assert samples and all(s["dataset_id"] == 1000 for s in samples)
    assert sum(s["goal_source"] == "gps" for s in samples) > len(samples) // 2, "goals come from the GPS"
    assert list((out / "wds/train").glob("shard-*.tar"))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["registry"]["datasets"]["husky_outdoor"]["id"] == 1000
    assert (out / "report/index.html").is_file() and "husky_outdoor" in (out / "report/index.html").read_text()

    # Editing the inline entry re-runs that dataset's tasks only (and the reductions).
    edited = dict(HUSKY_DATASET, camera=dict(HUSKY_DATASET["camera"], view_hfov_deg=55))
    again = tiny_build(out=out, **_husky(sample_dir, husky_root, edited)).report
    assert not again.failed
    for r in again.results:
        if ":" in r.label:  # per-source tasks are labelled dataset:source
            assert r.skipped == r.label.startswith("scand_jackal:"), r.label
    assert validate_build(out) == []


def test_registry_layers_validate_like_the_packaged_files(tmp_path: Path):
    packaged = packaged_registry()
    reg = build_registry(inline={"embodiments": [HUSKY], "datasets": {"husky_outdoor": HUSKY_DATASET}})
    assert reg.datasets["husky_outdoor"].topics["gps"] == (HUSKY_GPS,)
    assert set(packaged.datasets) < set(reg.datasets)
    # An override keeps the packaged name and id.
    over = build_registry(inline={"datasets": {"scand_spot": dict(HUSKY_DATASET, id=2, embodiment="spot")}})
    assert over.datasets["scand_spot"].topics["odom"] == (HUSKY_ODOM,)
    cases = {
        "user ids start at 1000": {"embodiments": [dict(HUSKY, id=17)]},
        "which embodiment 'jackal' already has": {"embodiments": [dict(HUSKY, id=1)]},
        "already has id 1": {"embodiments": [dict(HUSKY, name="jackal")]},
        "unknown embodiment 'husky'": {"datasets": {"husky_outdoor": HUSKY_DATASET}},
        "unknown key": {"embodiments": [HUSKY], "datasets": {"husky_outdoor": dict(HUSKY_DATASET, topic={})}},
        "unknown adapter": {"embodiments": [HUSKY], "datasets": {"husky_outdoor": dict(HUSKY_DATASET, adapter="zip")}},
        "unknown topic role": {
            "embodiments": [HUSKY],
            "datasets": {"husky_outdoor": dict(HUSKY_DATASET, topics={"imu": ["/imu"]})},
        },
        "used by both": {"embodiments": [HUSKY, dict(HUSKY, name="husky2")]},
    }
    for message, inline in cases.items():
        with pytest.raises(RegistryError, match=message):
            build_registry(inline=inline)


def test_a_spec_names_registry_files_relative_to_itself(sample_dir: Path, tmp_path: Path):
    (tmp_path / "robots").mkdir()
    (tmp_path / "robots/husky.yaml").write_text(
        yaml.safe_dump({"embodiments": [HUSKY], "datasets": {"husky_outdoor": HUSKY_DATASET}})
    )
    husky = [source("husky_outdoor", tmp_path, glob="*.bag")]
    loaded = load_spec(write_spec(tmp_path, registry=["robots/husky.yaml"], sources=husky))
    assert loaded.registry.embodiments["husky"].id == 1000 and loaded.sources[0].dataset == "husky_outdoor"
    fleet = [source("fleet", tmp_path, glob="*")]
    with pytest.raises(SpecError, match="missing.yaml"):
        load_spec(write_spec(tmp_path, registry=["robots/missing.yaml"], sources=fleet))
    with pytest.raises(SpecError, match="unknown dataset 'husky_outdoor'"):
        load_spec(write_spec(tmp_path, sources=husky))
