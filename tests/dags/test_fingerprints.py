"""The stat cache: sources re-hashed only when their signature changed; markers verified by
signature, by content with ``rehash``."""

from __future__ import annotations

import json
import os
from pathlib import Path

from fleetdata.dags.fingerprints import fingerprint_sources, source_fingerprint
from fleetdata.dags.tasks import Artefact, Task, TaskOutput, execute
from fleetdata.schemas import layout
from fleetdata.schemas.registry import packaged_registry
from fleetdata.schemas.sources import SourceRef
from fleetdata.storage.store import Store


def _hash_here(batches: list[list[str]]) -> list[list[str]]:
    from fleetdata.dags.fingerprints import content_hashes

    return [content_hashes(b) for b in batches]


def _sources(tmp_path: Path) -> list[SourceRef]:
    logs = tmp_path / "logs"
    (logs / "folder_log").mkdir(parents=True)
    (logs / "a.bag").write_bytes(b"a" * 100)
    (logs / "folder_log" / "x.mcap").write_bytes(b"x" * 50)
    (logs / "folder_log" / "metadata.yaml").write_bytes(b"m")
    (logs / "cal.json").write_bytes(b"{}")
    return [
        SourceRef(logs / "a.bag", "a.bag", "scand_jackal", "jackal-01", logs / "cal.json"),
        SourceRef(logs / "folder_log", "folder_log", "fleet", "r1", logs / "cal.json"),
        SourceRef(logs / "gone.bag", "gone.bag", "scand_jackal", "jackal-01", None),
    ]


def test_sources_are_hashed_once_then_only_when_their_signature_changes(tmp_path: Path):
    refs, registry, store = _sources(tmp_path), packaged_registry(), Store(tmp_path / "build")
    first, counts = fingerprint_sources(refs, registry, store, _hash_here)
    assert first == [source_fingerprint(r, registry) for r in refs]  # the cache changes no fingerprint
    assert counts == {"locations": 4, "hashed": 4, "cached": 0}
    again, counts = fingerprint_sources(refs, registry, store, _hash_here)
    assert again == first and counts["hashed"] == 1  # only the missing log is looked at again
    # A rewritten file inside a folder source: that source alone is re-hashed, and its fingerprint moves.
    mcap = tmp_path / "logs/folder_log/x.mcap"
    mcap.write_bytes(b"y" * 50)
    changed, counts = fingerprint_sources(refs, registry, store, _hash_here)
    assert counts["hashed"] == 2 and changed[0] == first[0] and changed[1] != first[1]
    # Same bytes, new mtime (a copy): re-hashed, same fingerprint; rehash reads everything.
    os.utime(tmp_path / "logs/a.bag", ns=(1, 1))
    touched, counts = fingerprint_sources(refs, registry, store, _hash_here)
    assert touched == changed and counts["hashed"] == 2
    _, counts = fingerprint_sources(refs, registry, store, _hash_here, rehash=True)
    assert counts["hashed"] == 4


def _writer(root: Path, *, upstream, payload: bytes) -> TaskOutput:
    (root / "out").mkdir(parents=True, exist_ok=True)
    (root / "out/a.bin").write_bytes(payload)
    return TaskOutput([Artefact("out/a.bin", "bin")])


def test_a_done_task_is_verified_by_signature_and_by_content_on_rehash(tmp_path: Path):
    task = Task("t", "1", "t", _writer, params={"payload": b"0123456789"})
    root = str(tmp_path / "build")
    first = execute(task, root, [])
    assert first.ok and not first.skipped
    assert execute(task, root, []).skipped
    art = tmp_path / "build/out/a.bin"
    # Rewritten with other bytes of the same size: its new mtime gives it away.
    art.write_bytes(b"9876543210")
    assert not execute(task, root, []).skipped and art.read_bytes() == b"0123456789"
    # Rewritten with its size and recorded mtime put back: trusted, until --rehash reads it.
    marker = json.loads(Store(root).read_bytes(layout.TASK_MARKER.format(stage="t", key=task.key)))
    art.write_bytes(b"xxxxxxxxxx")
    os.utime(art, ns=(0, marker["stats"]["out/a.bin"][1]))
    assert execute(task, root, []).skipped
    redone = execute(task, root, [], rehash=True)
    assert not redone.skipped and art.read_bytes() == b"0123456789"
