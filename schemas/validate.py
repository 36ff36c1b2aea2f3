"""Check tables and Parquet files against the schemas in :mod:`fleetdata.schemas.tables`.

``check_table`` returns a list of human-readable problems (empty means valid);
``validate_parquet`` raises :class:`SchemaError` naming the file and every problem.
Checks: field names and order, types, non-nullable fields holding nulls, fixed-size lists.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.schemas.tables import TABLES


class SchemaError(ValueError):
    """A table or file does not match its schema."""


def schema_for(table_name: str) -> pa.Schema:
    try:
        return TABLES[table_name]
    except KeyError:
        raise SchemaError(f"unknown table {table_name!r}; known: {', '.join(sorted(TABLES))}") from None


def check_schema(actual: pa.Schema, table_name: str) -> list[str]:
    """Problems with ``actual`` as a schema for ``table_name`` (ignores metadata)."""
    expected = schema_for(table_name)
    problems = []
    want, got = expected.names, actual.names
    missing = [n for n in want if n not in got]
    extra = [n for n in got if n not in want]
    if missing:
        problems.append(f"missing fields: {', '.join(missing)}")
    if extra:
        problems.append(f"unexpected fields: {', '.join(extra)}")
    if not missing and not extra and want != got:
        problems.append(f"field order differs: expected {want}, got {got}")
    for field in expected:
        if field.name not in got:
            continue
        other = actual.field(field.name)
        if not other.type.equals(field.type):
            problems.append(f"field {field.name!r}: expected type {field.type}, got {other.type}")
    return problems


def check_table(table: pa.Table, table_name: str) -> list[str]:
    """Problems with ``table`` as an instance of ``table_name``: schema plus null checks."""
    problems = check_schema(table.schema, table_name)
    for field in schema_for(table_name):
        if field.nullable or field.name not in table.column_names:
            continue
        nulls = table.column(field.name).null_count
        if nulls:
            problems.append(f"field {field.name!r} is not nullable but has {nulls} null(s)")
    return problems


def validate_table(table: pa.Table, table_name: str, where: str = "table") -> None:
    problems = check_table(table, table_name)
    if problems:
        raise SchemaError(f"{where} does not match schema {table_name!r}: " + "; ".join(problems))


def validate_parquet(path: str | Path, table_name: str) -> int:
    """Validate a Parquet file against ``table_name``; return its row count."""
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise SchemaError(f"{path}: cannot read as Parquet: {exc}") from exc
    validate_table(table, table_name, where=str(path))
    return int(table.num_rows)


def conform(table: pa.Table, table_name: str) -> pa.Table:
    """Cast ``table`` to the exact schema (types, nullability, metadata) and validate it; for writers."""
    schema = schema_for(table_name)
    missing = [n for n in schema.names if n not in table.column_names]
    if missing:
        raise SchemaError(f"table for {table_name!r} lacks fields: {', '.join(missing)}")
    try:
        cast = table.select(schema.names).cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise SchemaError(f"table for {table_name!r} cannot be cast to its schema: {exc}") from exc
    validate_table(cast, table_name)
    return cast
