"""Atomic file writes: write under a temporary name in the target folder, then rename.

Readers never see half a file, and a killed process leaves only ``.<name>.<pid>.tmp`` files,
which the build runner removes on its next start.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq


def temp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_parquet_atomic(table: pa.Table, path: Path, row_group_size: int | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    pq.write_table(table, tmp, compression="zstd", row_group_size=row_group_size)
    os.replace(tmp, path)


def write_json_atomic(data: Any, path: Path) -> None:
    """Sorted keys and a trailing newline: the same data gives the same bytes."""
    write_bytes_atomic((json.dumps(data, indent=1, sort_keys=True) + "\n").encode(), path)


def write_bytes_atomic(data: bytes, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)
