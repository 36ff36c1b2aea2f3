"""Atomic file writes, the build's "nothing half-written is ever visible" contract: write under a
temporary name in the target folder, then rename.

Readers never see half a file; a write that fails removes its temporary file, and a killed
process leaves only ``.<name>.<pid>.tmp`` files, which the build runner removes on its next start.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq


def temp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _replace_with(path: Path, write: Callable[[Path], Any]) -> None:
    """``write(tmp)``, then rename tmp to ``path``; on any failure the temporary file goes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_parquet_atomic(table: pa.Table, path: Path, row_group_size: int | None = None) -> None:
    _replace_with(path, lambda tmp: pq.write_table(table, tmp, compression="zstd", row_group_size=row_group_size))


def json_bytes(data: Any, compact: bool = False) -> bytes:
    """The build's JSON form: sorted keys, one-space indent (none if ``compact``) and a trailing
    newline, so the same data gives the same bytes. ``compact`` is for large documents that only
    programs read (the manifest): Python's C encoder cannot indent, and is about 4x faster."""
    text = (
        json.dumps(data, sort_keys=True, separators=(",", ":"))
        if compact
        else json.dumps(data, indent=1, sort_keys=True)
    )
    return (text + "\n").encode()


def write_json_atomic(data: Any, path: Path) -> None:
    write_bytes_atomic(json_bytes(data), path)


def write_bytes_atomic(data: bytes, path: Path) -> None:
    _replace_with(path, lambda tmp: tmp.write_bytes(data))


def copy_file_atomic(src: Path, path: Path) -> None:
    _replace_with(path, lambda tmp: shutil.copyfile(src, tmp))
