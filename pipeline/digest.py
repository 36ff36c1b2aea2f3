"""Content hashes of files and folders (sha256, hex), read in 1 MiB blocks."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _update(h, path: Path) -> None:
    with path.open("rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    _update(h, Path(path))
    return h.hexdigest()


def tree_sha256(path: Path) -> str:
    """Hash of a file, or of a folder's files (names relative to it, sorted, then contents)."""
    path = Path(path)
    if path.is_file():
        return file_sha256(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(os.fsencode(f.relative_to(path).as_posix()) + b"\0")  # any file name, UTF-8 or not
        _update(h, f)
    return h.hexdigest()
