"""The shard formats' writer side: Chunks -> CHUNKS rows, tar members, shard files, shard index bytes.

Every function is deterministic (same chunks, same bytes); :mod:`fleetdata.schemas.shard_format` states the
layout and :mod:`.reader` is the exact inverse. :class:`ParquetShardWriter` and :class:`TarShardWriter`
write one shard file each (:func:`shard_writer` picks one by format); ``close`` returns the shard's
index entry for :func:`index_bytes`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.schemas.shard_format import (
    ARRAYS,
    EPISODE_FLOATS,
    FLAGS,
    INDEX_VERSION,
    INT16S,
    META,
    TAR_BLOCK,
    Chunk,
    crc32,
)
from fleetdata.schemas.tables import CHUNKS
from fleetdata.schemas.validate import conform
from fleetdata.storage.atomic import temp_path

if TYPE_CHECKING:
    from _typeshed import ReadableBuffer

# --- Parquet rows ---------------------------------------------------------------------------------


def _nested(a: np.ndarray) -> pa.Array:
    """[n, ...] float32 -> one list<fixed_size_list<float32, prod(...)>> row."""
    flat = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), pa.float32()), int(np.prod(a.shape[1:])))
    return pa.ListArray.from_arrays(pa.array([0, len(a)], pa.int32()), flat)


def chunks_table(chunks: Sequence[Chunk]) -> pa.Table:
    """CHUNKS rows (validated) of ``chunks``, in order."""
    cols: dict[str, pa.Array] = {}
    for name in META:
        cols[name] = pa.array([getattr(c, name) for c in chunks])
    cols["frames"] = pa.array([list(c.frames) for c in chunks], pa.list_(pa.binary()))
    cols["target_ticks"] = pa.array([c.target_ticks.tolist() for c in chunks], pa.list_(pa.int32()))
    for name in ARRAYS:
        cols[name] = pa.concat_arrays([_nested(getattr(c, name)) for c in chunks])
    cols["goal_source"] = pa.array([list(c.goal_source) for c in chunks], pa.list_(pa.string()))
    for name in FLAGS:
        cols[name] = pa.array([getattr(c, name).tolist() for c in chunks], pa.list_(pa.bool_()))
    for name in INT16S:
        cols[name] = pa.array([getattr(c, name).tolist() for c in chunks], pa.list_(pa.int16()))
    for name in EPISODE_FLOATS:
        cols[name] = pa.array([getattr(c, name) for c in chunks], pa.float32())
    return conform(pa.table(cols), "chunks")


# --- WebDataset members ---------------------------------------------------------------------------


def npy_bytes(a: np.ndarray) -> bytes:
    """``a`` as a little-endian float32 ``.npy`` member (the reader checks its header byte for byte)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, dtype="<f4"), allow_pickle=False)
    return buf.getvalue()


def chunk_members(chunk: Chunk) -> list[tuple[str, bytes]]:
    """The tar members of one chunk, in their fixed order."""
    key = chunk.chunk_id
    meta = {name: getattr(chunk, name) for name in META}
    meta |= {
        "target_ticks": chunk.target_ticks.tolist(),
        "goal_source": list(chunk.goal_source),
        **{name: getattr(chunk, name) for name in EPISODE_FLOATS},
        "n_frames": len(chunk.frames),
    }
    meta |= {f: getattr(chunk, f).tolist() for f in (*FLAGS, *INT16S)}
    members = [(f"{key}.json", json.dumps(meta, sort_keys=True, separators=(",", ":")).encode())]
    members += [(f"{key}.{name}.npy", npy_bytes(getattr(chunk, name))) for name in ARRAYS]
    members += [(f"{key}.frame{i:04d}.jpg", jpeg) for i, jpeg in enumerate(chunk.frames)]
    return members


def tar_member(name: str, data: bytes) -> bytes:
    """One USTAR member (header, data, zero padding) with fixed owner, mode and mtime."""
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    pad = -len(data) % TAR_BLOCK
    return info.tobuf(format=tarfile.USTAR_FORMAT, encoding="utf-8", errors="strict") + data + b"\0" * pad


def tar_end(size_so_far: int) -> bytes:
    """End-of-archive blocks, padded to tar's 10 KiB record like ``tarfile`` does."""
    end = 2 * TAR_BLOCK
    return b"\0" * (end + (-(size_so_far + end) % tarfile.RECORDSIZE))


# --- shard files ----------------------------------------------------------------------------------


class _HashingFile:
    """A write-only file that hashes and counts what goes through it (the shard's sha256 and size
    without reading the file back)."""

    def __init__(self, f: BinaryIO):
        self.f, self.hash, self.size, self.closed = f, hashlib.sha256(), 0, False

    def write(self, data: ReadableBuffer) -> int:
        data = bytes(data)
        self.f.write(data)
        self.hash.update(data)
        self.size += len(data)
        return len(data)

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        if not self.closed:
            self.f.close()
            self.closed = True


class _ShardFile:
    """One shard file being written under a temporary name; ``close`` renames it into place and
    returns its index entry (name, sha256, bytes, counts, per-chunk lists)."""

    chunk_fields: tuple[str, ...] = ("n_targets", "dataset_id", "embodiment_id")

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.tmp = temp_path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = _HashingFile(open(self.tmp, "wb"))
        self.chunks: dict[str, list[int]] = {name: [] for name in self.chunk_fields}

    def add(self, chunk: Chunk) -> None:
        """Append ``chunk`` (chunks go in index order)."""
        self.chunks["n_targets"].append(chunk.n_targets)
        self.chunks["dataset_id"].append(chunk.dataset_id)
        self.chunks["embodiment_id"].append(chunk.embodiment_id)

    def _finish(self) -> None:
        raise NotImplementedError

    def close(self) -> dict[str, Any]:
        self._finish()
        self.file.close()
        os.replace(self.tmp, self.path)
        return {
            "name": self.path.name,
            "sha256": self.file.hash.hexdigest(),
            "bytes": self.file.size,
            "n_chunks": len(self.chunks["n_targets"]),
            "n_samples": int(sum(self.chunks["n_targets"])),
            "chunks": self.chunks,
        }

    def abort(self) -> None:
        """Drop the shard: nothing half-written stays."""
        self.file.close()
        self.tmp.unlink(missing_ok=True)


class ParquetShardWriter(_ShardFile):
    """A Parquet shard: one CHUNKS row group per chunk (readers fetch a chunk by row-group index),
    data page checksums on."""

    def __init__(self, path: str | Path):
        super().__init__(path)
        # JPEGs do not compress; statistics on binary frames would only bloat the footer.
        self.writer = pq.ParquetWriter(
            self.file,
            CHUNKS,
            compression={n: ("none" if n == "frames" else "zstd") for n in CHUNKS.names},
            write_statistics=False,
            write_page_checksum=True,
        )

    def add(self, chunk: Chunk) -> None:
        super().add(chunk)
        self.writer.write_table(chunks_table([chunk]))

    def _finish(self) -> None:
        self.writer.close()


class TarShardWriter(_ShardFile):
    """A WebDataset tar shard: each chunk's members (:func:`chunk_members`) as one block whose byte
    range and crc32 go into the index."""

    chunk_fields = (*_ShardFile.chunk_fields, "offset", "size", "crc32")

    def add(self, chunk: Chunk) -> None:
        super().add(chunk)
        block = b"".join(tar_member(name, data) for name, data in chunk_members(chunk))
        self.chunks["offset"].append(self.file.size)
        self.chunks["size"].append(len(block))
        self.chunks["crc32"].append(crc32(block))
        self.file.write(block)

    def _finish(self) -> None:
        self.file.write(tar_end(self.file.size))


SHARD_WRITERS: dict[str, type[ParquetShardWriter] | type[TarShardWriter]] = {
    "parquet": ParquetShardWriter,
    "wds": TarShardWriter,
}


def shard_writer(fmt: str, path: str | Path) -> ParquetShardWriter | TarShardWriter:
    """An open writer of one shard of format ``fmt`` (``parquet`` or ``wds``) at ``path``."""
    try:
        return SHARD_WRITERS[fmt](path)
    except KeyError:
        raise ValueError(f"unknown shard format {fmt!r}; expected one of {sorted(SHARD_WRITERS)}") from None


# --- index ----------------------------------------------------------------------------------------


def index_bytes(fmt: str, split: str, shards: Sequence[Mapping[str, Any]]) -> bytes:
    """The index of one ``<format>/<split>`` folder (``layout.SHARD_INDEX``): compact, sorted keys, so same
    content, same bytes.
    Each shard mapping has name, sha256, bytes, n_chunks, n_samples and ``chunks`` (per-chunk lists)."""
    doc = {"fleetdata.shard_index": INDEX_VERSION, "format": fmt, "split": split, "shards": list(shards)}
    return (json.dumps(doc, sort_keys=True, separators=(",", ":")) + "\n").encode()
