"""Source fingerprints, re-hashing only what changed (a stat cache).

A source's fingerprint, which every task of it is keyed by, hashes its identity (dataset, source,
robot instance), the split and camera placement the spec gives it (if any: a change re-runs that
source's tasks), its dataset's and embodiment's registry entries (topics, camera view,
normalisation, speed limits: editing them re-runs that dataset's tasks) and the content hashes of
its log and calibration (:func:`fleetdata.storage.digest.tree_sha256`).

Content hashes are kept in the build's stat cache, ``.cache/sources.json``
(:data:`fleetdata.schemas.layout.SOURCE_STAT_CACHE`): location -> [signature, sha256], the signature
being :func:`fleetdata.storage.store.tree_signature`'s (sizes and mtime_ns on a local disk;
sizes and ETags or version ids on an object store, from one listing per bucket). A location
whose signature is unchanged keeps its hash without being read; ``rehash=True`` reads every
location again. The locations to hash are hashed on the cluster, in batches.
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import fsspec

from fleetdata.schemas import layout
from fleetdata.schemas.registry import Registry
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.atomic import json_bytes
from fleetdata.storage.digest import tree_sha256
from fleetdata.storage.store import Store, files_signature, is_remote, tree_signature

HASH_BATCH = 64  # locations per hashing task: dask's per-task overhead would dominate small files


def source_fingerprint(
    ref: SourceRef, registry: Registry, content: dict[str, str] | None = None, entries: dict | None = None
) -> str:
    """The fingerprint of ``ref`` (module docstring); ``content``: location -> content hash
    (:func:`content_hash`) of its log and calibration (None: hash them now); ``entries``: a
    memo of :func:`registry_entries` per dataset, for many sources at once."""
    if content is None:
        content = {str(loc): content_hash(str(loc)) for loc in source_locations(ref)}
    if entries is None or ref.dataset not in entries:
        entries = {ref.dataset: registry_entries(registry, ref.dataset), **(entries or {})}
    h = hashlib.sha256(f"{ref.dataset}\0{ref.source}\0{ref.robot_instance}\0".encode())
    h.update(entries[ref.dataset])
    for location in (ref.path, ref.calibration):
        h.update((content[str(location)] if location is not None else "none").encode())
    for location in ref.companions:
        h.update(content[str(location)].encode())
    if ref.split is not None:  # only then: the sources of specs that give no split keep their keys
        h.update(f"\0split\0{ref.split}".encode())
    if ref.camera is not None:  # likewise: a source's own camera placement (dags.spec)
        h.update(b"\0camera\0" + json.dumps(dataclasses.asdict(ref.camera), sort_keys=True).encode())
    return h.hexdigest()


def source_locations(ref: SourceRef) -> list[str]:
    """Every location a source's content hash covers: its log, calibration and companions."""
    return [str(loc) for loc in (ref.path, ref.calibration, *ref.companions) if loc is not None]


def registry_entries(registry: Registry, dataset_name: str) -> bytes:
    """The registry entries a dataset's sources are keyed by (its dataset and embodiment), as bytes."""
    dataset = registry.datasets.get(dataset_name)
    embodiment = registry.embodiments.get(dataset.embodiment) if dataset else None
    entries = [dataclasses.asdict(e) if e else None for e in (dataset, embodiment)]
    if entries[0] is not None:
        # Keyed per source instead (SourceRef.split, resolved from it): so a dataset's split re-keys
        # exactly the sources it decides, and builds from before the field existed keep their keys.
        del entries[0]["split"]
    return json.dumps(entries, sort_keys=True, default=str).encode()


def content_hash(location: str) -> str:
    """A file or folder's content hash; a stand-in naming why when it has none (absent,
    unreadable): the ingest task then reports that file, and the rest of the build goes on."""
    try:
        if not is_remote(location) and not Path(location).exists():
            return "missing"
        return tree_sha256(location)
    except FileNotFoundError:
        return "missing"
    except OSError as exc:
        return f"unreadable: {type(exc).__name__} {exc.errno}"


def content_hashes(locations: Sequence[str]) -> list[str]:
    """:func:`content_hash` of each location (one cluster task's batch)."""
    return [content_hash(loc) for loc in locations]


def _is_hash(value: str) -> bool:
    return len(value) == 64 and all(c in "0123456789abcdef" for c in value)


def signatures(locations: Sequence[str]) -> dict[str, str | None]:
    """Each location's tree signature (None: absent or unreadable); remote locations from one
    listing of their common folder per bucket instead of one request each."""
    out: dict[str, str | None] = {}
    by_bucket: dict[str, list[str]] = {}
    for loc in locations:
        if is_remote(loc):
            proto, rest = loc.split("://", 1)
            by_bucket.setdefault(f"{proto}://{rest.split('/', 1)[0]}", []).append(loc)
            continue
        try:
            out[loc] = tree_signature(loc)
        except OSError:
            out[loc] = None
    for locs in by_bucket.values():
        out.update(_listed_signatures(sorted(set(locs))))
    return out


def _listed_signatures(locations: list[str]) -> dict[str, str | None]:
    """Signatures of locations in one bucket, from a listing of their longest common folder."""
    fs, _ = fsspec.core.url_to_fs(locations[0])
    paths = [fsspec.core.url_to_fs(loc)[1].rstrip("/") for loc in locations]
    common = paths[0].rsplit("/", 1)[0] if len(paths) == 1 else _common_folder(paths)
    listing = fs.find(common, detail=True, withdirs=False)
    names = sorted(n for n, info in listing.items() if info.get("type", "file") == "file")
    out = {}
    for loc, path in zip(locations, paths):
        i = bisect.bisect_left(names, path)
        files = {}
        while i < len(names) and (names[i] == path or names[i].startswith(path + "/")):
            files[names[i][len(path) + 1 :]] = listing[names[i]]
            i += 1
        out[loc] = files_signature(files)
    return out


def _common_folder(paths: list[str]) -> str:
    parts = [p.split("/") for p in paths]
    common = []
    for level in zip(*parts):
        if len(set(level)) != 1:
            break
        common.append(level[0])
    return "/".join(common[: max(1, min(len(p) for p in parts) - 1)])


def fingerprint_sources(
    refs: Sequence[SourceRef],
    registry: Registry,
    store: Store,
    hash_many: Callable[[list[list[str]]], list[list[str]]],
    rehash: bool = False,
) -> tuple[list[str], dict]:
    """Every source's fingerprint, hashing only locations whose signature changed (module
    docstring); ``hash_many`` runs :func:`content_hashes` over batches of locations (on the
    cluster). Returns (fingerprints, counts: locations, hashed, cached); the cache is rewritten
    when it changed."""
    locations = sorted({loc for r in refs for loc in source_locations(r)})
    try:
        cache = json.loads(store.read_bytes(layout.SOURCE_STAT_CACHE))
    except (FileNotFoundError, ValueError):
        cache = {}
    sigs = signatures(locations)
    content: dict[str, str] = {}
    todo = []
    for loc in locations:
        entry = cache.get(loc)
        if not rehash and sigs[loc] is not None and entry is not None and entry[0] == sigs[loc]:
            content[loc] = entry[1]
        else:
            todo.append(loc)
    batches = [todo[i : i + HASH_BATCH] for i in range(0, len(todo), HASH_BATCH)]
    for batch, hashes in zip(batches, hash_many(batches) if batches else []):
        content.update(zip(batch, hashes))
    # Only real content hashes are kept: a missing or unreadable location is looked at again.
    fresh = {loc: [sigs[loc], content[loc]] for loc in locations if sigs[loc] is not None and _is_hash(content[loc])}
    if fresh != cache:
        store.write_bytes(layout.SOURCE_STAT_CACHE, json_bytes(fresh))
    counts = {"locations": len(locations), "hashed": len(todo), "cached": len(locations) - len(todo)}
    entries = {name: registry_entries(registry, name) for name in sorted({r.dataset for r in refs})}
    return [source_fingerprint(r, registry, content, entries) for r in refs], counts
