"""The chunk index a loader plans over: every chunk of one split, from one or more shard folders.

A *source* is a local path or fsspec URL of a build folder holding ``parquet/<split>/`` and/or
``wds/<split>/`` (``fmt=None`` prefers ``wds``), of one of its format folders (``<build>/wds``) or
of one of its shard folders (``<build>/wds/train``). A shard folder holds shards only; its index
is the build's ``shards/<format>/<split>.index.json`` (:data:`fleetdata.schemas.layout.SHARD_INDEX`,
written by :mod:`fleetdata.pipeline.shards.stage`). :func:`load_index` reads each source's index
into flat per-chunk arrays; chunk ``i`` of the result is
``(shard[i], pos[i])``: position ``pos`` in shard ``shards[shard[i]]``. Nothing else is read.
An index file that is not valid (garbage, truncated) raises :class:`ShardReadError`
naming it; a valid index of another version or split raises :class:`ShardIndexError`.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import fsspec
import numpy as np

from fleetdata.schemas import layout
from fleetdata.schemas.shard_format import FORMATS, INDEX_VERSION


class ShardReadError(RuntimeError):
    """A shard or shard index is missing, truncated or corrupt; the message names it (and the chunk, if known)."""


class ShardIndexError(ValueError):
    """A source has no usable index."""


@dataclass(frozen=True)
class ShardRef:
    url: str  # fsspec URL or local path
    fmt: str
    sha256: str
    bytes: int


@dataclass(frozen=True, eq=False)
class ChunkIndex:
    shards: tuple[ShardRef, ...]
    shard: np.ndarray  # int32 [n_chunks]
    pos: np.ndarray  # int32: chunk position in its shard (Parquet row group, tar order)
    n_targets: np.ndarray  # int32
    dataset_id: np.ndarray  # int16
    embodiment_id: np.ndarray  # int16
    offset: np.ndarray  # int64: byte range of a tar chunk's members (0 for Parquet)
    size: np.ndarray  # int64
    crc32: np.ndarray  # int64: crc32 of that range (0 for Parquet)

    @property
    def n_chunks(self) -> int:
        return len(self.shard)

    @property
    def n_samples(self) -> int:
        return int(self.n_targets.sum())

    def fingerprint(self) -> str:
        """Identifies the data (shard hashes, in order): a resume state only fits the same data."""
        return hashlib.sha256("\n".join(s.sha256 for s in self.shards).encode()).hexdigest()[:16]


def _join(base: str, *parts: str) -> str:
    return "/".join([base.rstrip("/"), *parts])


def _index_url(source: str, split: str, fmt: str | None) -> tuple[str, str]:
    """(the index of ``split`` for ``source``, the shard folder it indexes): ``source`` is a shard
    folder, a format folder or a build root (module docstring)."""
    fs, _ = fsspec.core.url_to_fs(source)
    base = source.rstrip("/") if "://" in source else os.path.abspath(source)  # a local path's parents by name
    parent, _, name = base.rpartition("/")
    grandparent, _, parent_name = parent.rpartition("/")
    candidates = []  # (build root, format): the shard folder is <build root>/<format>/<split>
    if name == split and parent_name in FORMATS and fmt in (None, parent_name):
        candidates.append((grandparent, parent_name))
    if name in FORMATS and fmt in (None, name):
        candidates.append((parent, name))
    candidates += [(base, f) for f in ((fmt,) if fmt else ("wds", "parquet"))]
    for root, f in candidates:
        rel = layout.SHARD_INDEX.format(fmt=f, split=split)
        if root and fs.exists(_join(root, rel)):
            return _join(root, rel), _join(root, layout.SHARDS.format(fmt=f, split=split))
    looked = ", ".join(_join(r, layout.SHARD_INDEX.format(fmt=f, split=split)) for r, f in candidates if r)
    raise ShardIndexError(f"{source}: no shard index for split {split!r} (looked for {looked})")


def _garbage(url: str, exc: Exception) -> Exception:
    """The loaders' read error for an index file that is not what :mod:`fleetdata.pipeline.shards.stage` writes."""
    return ShardReadError(f"{url}: not a readable shard index: {type(exc).__name__}: {exc}")


def _read_index(url: str) -> dict[str, Any]:
    """The shard index at ``url`` as a JSON object; raises ``ShardReadError`` naming it otherwise."""
    try:
        with fsspec.open(url, "rb") as f:
            doc = json.load(f)
    except (ValueError, OSError) as exc:  # ValueError: bad JSON or UTF-8
        raise _garbage(url, exc) from exc
    if not isinstance(doc, dict):
        raise _garbage(url, TypeError(f"a JSON {type(doc).__name__}, not an object"))
    return doc


def load_index(sources: str | Sequence[str], split: str = "train", fmt: str | None = None) -> ChunkIndex:
    """The chunks of ``split`` in every source, sources in the given order, shards in index order."""
    if fmt is not None and fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {FORMATS} or None, got {fmt!r}")
    shards: list[ShardRef] = []
    cols: dict[str, list[np.ndarray]] = {
        k: [] for k in ("shard", "pos", "n_targets", "dataset_id", "embodiment_id", "offset", "size", "crc32")
    }
    for source in [sources] if isinstance(sources, str) else list(sources):
        url, folder = _index_url(str(source), split, fmt)
        doc = _read_index(url)
        if doc.get("fleetdata.shard_index") != INDEX_VERSION:
            raise ShardIndexError(f"{url}: not a version-{INDEX_VERSION} shard index")
        if doc.get("split") != split:
            raise ShardIndexError(f"{url}: indexes split {doc.get('split')!r}, not {split!r}")
        try:
            for s in doc["shards"]:
                c = s["chunks"]
                n = s["n_chunks"]
                cols["shard"].append(np.full(n, len(shards), np.int32))
                cols["pos"].append(np.arange(n, dtype=np.int32))
                for k in ("n_targets", "dataset_id", "embodiment_id"):
                    cols[k].append(np.asarray(c[k], np.int64))
                for k in ("offset", "size", "crc32"):
                    cols[k].append(np.asarray(c.get(k, np.zeros(n)), np.int64))
                shards.append(ShardRef(_join(folder, s["name"]), doc["format"], s["sha256"], s["bytes"]))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise _garbage(url, exc) from exc
    cat = {k: np.concatenate(v) if v else np.zeros(0, np.int64) for k, v in cols.items()}
    return ChunkIndex(
        tuple(shards),
        cat["shard"].astype(np.int32),
        cat["pos"].astype(np.int32),
        cat["n_targets"].astype(np.int32),
        cat["dataset_id"].astype(np.int16),
        cat["embodiment_id"].astype(np.int16),
        cat["offset"],
        cat["size"],
        cat["crc32"],
    )
