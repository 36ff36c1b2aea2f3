"""Content hashes of files and folders (sha256, hex), read in 1 MiB blocks; a folder or file may
also be an fsspec URL (:mod:`fleetdata.storage.store`), with the same hash as a local copy."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

from fleetdata.storage.store import hash_stream, is_remote, posix_order, tree_files

if TYPE_CHECKING:
    from _hashlib import HASH


def _update(h: HASH, path: Path) -> None:
    with path.open("rb") as fh:
        hash_stream(h, fh)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    _update(h, Path(path))
    return h.hexdigest()


def tree_sha256(path: Path | str) -> str:
    """Hash of a file, or of a folder's files (names relative to it, sorted, then contents).
    Raises FileNotFoundError for a URL with nothing there."""
    if is_remote(path):
        return _remote_tree_sha256(str(path))
    path = Path(path)
    if path.is_file():
        return file_sha256(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(os.fsencode(f.relative_to(path).as_posix()) + b"\0")  # any file name, UTF-8 or not
        _update(h, f)
    return h.hexdigest()


def _remote_tree_sha256(url: str) -> str:
    fs, root, files = tree_files(url)
    if not files:
        raise FileNotFoundError(url)
    h = hashlib.sha256()
    for name in sorted(files, key=posix_order):
        if name:
            h.update(os.fsencode(name) + b"\0")
        with fs.open(f"{root}/{name}" if name else root, "rb") as fh:
            hash_stream(h, fh)
    return h.hexdigest()
