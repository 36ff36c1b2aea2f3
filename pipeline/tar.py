"""Deterministic USTAR tar members, written and read without ``tarfile``'s per-member overhead.

:func:`tar_member` gives the bytes of one member (header, data, zero padding) with fixed owner,
mode and mtime, so equal inputs give equal archives; :func:`tar_end` the end-of-archive blocks;
:func:`iter_tar_members` reads a run of such members back. Python's ``tarfile`` and the
``webdataset`` library read the result like any tar.
"""

from __future__ import annotations

import tarfile
from collections.abc import Iterator

TAR_BLOCK = 512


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


def iter_tar_members(buf: bytes) -> Iterator[tuple[str, bytes]]:
    """(name, data) of the members in ``buf``, a run of whole USTAR members as :func:`tar_member`
    writes them; raises ValueError on a bad header or data cut short. (Headers are parsed here,
    not by ``tarfile``, which costs more than decoding a frame; readers check a crc32 over the
    whole run, so header checksums are not re-verified.)"""
    pos = 0
    while pos < len(buf):
        header = buf[pos:pos + TAR_BLOCK]
        if len(header) < TAR_BLOCK or header[257:262] != b"ustar":
            raise ValueError(f"no USTAR header at byte {pos}")
        name = header[:100].split(b"\0", 1)[0].decode()
        size = int(header[124:136].split(b"\0", 1)[0].strip() or b"0", 8)
        start = pos + TAR_BLOCK
        if start + size > len(buf):
            raise ValueError(f"member {name} is cut short ({len(buf) - start} of {size} bytes)")
        yield name, buf[start:start + size]
        pos = start + size + (-size % TAR_BLOCK)
