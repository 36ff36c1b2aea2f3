"""The shard formats' reader side: CHUNKS rows and tar members -> Chunks, each checked.

The exact inverse of :mod:`.writer` (bit-exact round trip); every function raises ValueError (or
KeyError for a missing member) on input the writer could not have produced.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import pyarrow as pa

from fleetdata.schemas.shard_format import ARRAYS, EPISODE_FLOATS, FLAGS, INT16S, META, TAR_BLOCK, Chunk
from fleetdata.schemas.shard_format.writer import npy_bytes


def _values(column: pa.ChunkedArray | pa.Array, row: int) -> pa.Array:
    """The list values of one row of a list column."""
    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    return col[row].values


def chunks_from_table(table: pa.Table) -> list[Chunk]:
    """Inverse of :func:`.writer.chunks_table` (bit-exact); raises ValueError on inconsistent rows."""
    out = []
    cols = {name: table.column(name).combine_chunks() for name in table.column_names}
    for r in range(table.num_rows):
        meta = {name: cols[name][r].as_py() for name in META}
        arrays = {
            name: _values(cols[name], r).flatten().to_numpy(zero_copy_only=False).reshape(-1, *shape)
            for name, shape in ARRAYS.items()
        }
        chunk = Chunk(
            **meta,
            frames=tuple(_values(cols["frames"], r).to_pylist()),
            target_ticks=_values(cols["target_ticks"], r).to_numpy(zero_copy_only=False),
            **arrays,
            goal_source=tuple(_values(cols["goal_source"], r).to_pylist()),
            **{f: _values(cols[f], r).to_numpy(zero_copy_only=False) for f in (*FLAGS, *INT16S)},
            **{name: cols[name][r].as_py() for name in EPISODE_FLOATS},
        )
        chunk.check()
        out.append(chunk)
    return out


def _from_npy(data: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """The float32 array of ``shape`` in ``data``, written by :func:`.writer.npy_bytes`. The header must be
    exactly the one ``np.save`` writes for that shape; checking it byte for byte avoids
    ``np.load``'s header parser (``ast``, which CPython 3.11 can trip in forked workers)."""
    nbytes = 4 * int(np.prod(shape))
    expected = npy_bytes(np.zeros(shape, "<f4"))
    header = expected[: len(expected) - nbytes]
    if not data.startswith(header) or len(data) != len(expected):
        raise ValueError(f"not a float32 {list(shape)} .npy member")
    return np.frombuffer(data, "<f4", offset=len(header)).reshape(shape)


def chunk_from_members(members: Mapping[str, bytes], key: str) -> Chunk:
    """Inverse of :func:`.writer.chunk_members` for the members of ``key``; raises ValueError/KeyError."""
    meta = json.loads(members[f"{key}.json"])
    if meta["chunk_id"] != key:
        raise ValueError(f"member {key}.json describes chunk {meta['chunk_id']!r}")
    n = len(meta["target_ticks"])
    # Fields passed by name through **: mypy cannot match a dict's keys to Chunk's, so values are Any.
    arrays: dict[str, Any] = {
        name: _from_npy(members[f"{key}.{name}.npy"], (n, *shape)) for name, shape in ARRAYS.items()
    }
    flags: dict[str, Any] = {f: np.asarray(meta[f], bool) for f in FLAGS}
    int16s: dict[str, Any] = {f: np.asarray(meta[f], np.int16) for f in INT16S}
    floats: dict[str, Any] = {name: float(np.float32(meta[name])) for name in EPISODE_FLOATS}
    chunk = Chunk(
        **{name: meta[name] for name in META},
        frames=tuple(members[f"{key}.frame{i:04d}.jpg"] for i in range(meta["n_frames"])),
        target_ticks=np.asarray(meta["target_ticks"], np.int32),
        **arrays,
        goal_source=tuple(meta["goal_source"]),
        **flags,
        **int16s,
        **floats,
    )
    chunk.check()
    return chunk


def iter_tar_members(buf: bytes) -> Iterator[tuple[str, bytes]]:
    """(name, data) of the members in ``buf``, a run of whole USTAR members as :func:`.writer.tar_member`
    writes them; raises ValueError on a bad header or data cut short. (Headers are parsed here,
    not by ``tarfile``, which costs more than decoding a frame; readers check a crc32 over the
    whole run, so header checksums are not re-verified.)"""
    pos = 0
    while pos < len(buf):
        header = buf[pos : pos + TAR_BLOCK]
        if len(header) < TAR_BLOCK or header[257:262] != b"ustar":
            raise ValueError(f"no USTAR header at byte {pos}")
        name = header[:100].split(b"\0", 1)[0].decode()
        size = int(header[124:136].split(b"\0", 1)[0].strip() or b"0", 8)
        start = pos + TAR_BLOCK
        if start + size > len(buf):
            raise ValueError(f"member {name} is cut short ({len(buf) - start} of {size} bytes)")
        yield name, buf[start : start + size]
        pos = start + size + (-size % TAR_BLOCK)
