"""Schemas, registries and the Parquet validator."""

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.schemas.registry import RegistryError, load_datasets, load_embodiments
from fleetdata.schemas.tables import TABLES
from fleetdata.schemas.validate import SchemaError, conform, validate_parquet

# The registry is append-only: these ids must never change meaning.
FROZEN_EMBODIMENTS = {
    0: "fleet_delivery",
    1: "jackal",
    2: "spot",
    3: "sacson_robot",
    4: "unitree_go2",
    5: "human_walking",
}
FROZEN_DATASETS = {0: "fleet", 1: "scand_jackal", 2: "scand_spot", 3: "sacson", 4: "gnm_processed"}


def test_every_design_table_has_a_schema_with_documented_fields():
    assert set(TABLES) == {
        "episodes",
        "timeline",
        "frames",
        "samples",
        "chunks",
        "preference_pairs",
        "interventions",
        "quarantine",
    }
    for name, schema in TABLES.items():
        for field in schema:
            assert field.metadata and b"doc" in field.metadata, f"{name}.{field.name} lacks a doc"
            if field.name.endswith(("_m", "_ns", "_rad", "_mps", "_deg")):
                assert b"unit" in field.metadata, f"{name}.{field.name} lacks a unit"


def test_registry_ids_are_stable():
    emb = load_embodiments()
    assert {e.id: e.name for e in emb.values()} | FROZEN_EMBODIMENTS == {e.id: e.name for e in emb.values()}
    ds = load_datasets()
    assert {d.id: d.name for d in ds.values()} | FROZEN_DATASETS == {d.id: d.name for d in ds.values()}
    assert ds["fleet"].topics["video"][0] == "/camera/front/h264"


def test_registry_rejects_duplicate_ids_and_unknown_embodiments(tmp_path: Path):
    bad = tmp_path / "emb.yaml"
    bad.write_text(
        "embodiments:\n - {id: 0, name: a, description: x, max_speed_mps: 1, max_yaw_rate_radps: 1}\n"
        " - {id: 0, name: b, description: y, max_speed_mps: 1, max_yaw_rate_radps: 1}\n"
    )
    with pytest.raises(RegistryError, match="used by both"):
        load_embodiments(bad)
    ds = tmp_path / "ds.yaml"
    ds.write_text("datasets:\n  x: {id: 9, adapter: ros1_bag, embodiment: nobody}\n")
    with pytest.raises(RegistryError, match="unknown embodiment 'nobody'"):
        load_datasets(ds)


def _quarantine_rows(**override):
    row = {
        "source": "scand/a.bag",
        "stage": "ingest",
        "reason": "unreadable",
        "detail": "truncated",
        "episode_id": None,
        "t_start_ns": None,
        "t_end_ns": None,
    } | override
    return pa.table({k: [v] for k, v in row.items()})


def test_validator_accepts_conforming_file_and_names_problems(tmp_path: Path):
    good = tmp_path / "q.parquet"
    pq.write_table(conform(_quarantine_rows(), "quarantine"), good)
    assert validate_parquet(good, "quarantine") == 1

    wrong = tmp_path / "wrong.parquet"
    pq.write_table(_quarantine_rows().drop_columns(["reason"]).append_column("extra", pa.array([1])), wrong)
    with pytest.raises(SchemaError) as err:
        validate_parquet(wrong, "quarantine")
    assert str(wrong) in str(err.value) and "missing fields: reason" in str(err.value)
    assert "unexpected fields: extra" in str(err.value)

    nulls = tmp_path / "nulls.parquet"
    pq.write_table(_quarantine_rows(source=None), nulls)
    with pytest.raises(SchemaError, match="'source' is not nullable"):
        validate_parquet(nulls, "quarantine")

    garbage = tmp_path / "garbage.parquet"
    garbage.write_bytes(b"not parquet")
    with pytest.raises(SchemaError, match="cannot read as Parquet"):
        validate_parquet(garbage, "quarantine")


def test_conform_rejects_uncastable_types():
    with pytest.raises(SchemaError, match="cannot be cast"):
        conform(_quarantine_rows(t_start_ns="yesterday"), "quarantine")
