"""Where a build or a source lives: a local path or an fsspec URL (``s3://``, ``gs://``,
``file://``), and the operations a build needs there, with semantics that hold on object stores.

A :class:`Store` is a root location; its methods take paths relative to it (posix, ``/``):

- ``write_bytes`` / ``put_file``: readers see the old file or the whole new one, never part of
  one. A local file is written under a temporary name and renamed; on an object store each PUT is
  atomic per object, so there is no rename (and no temporary object) there;
- ``signature``: what names one version of a file without reading it, JSON-able: ``[size,
  mtime_ns]`` on a local disk, ``[size, version]`` on an object store (its version id, else its
  ETag or generation), None when the file is absent;
- ``create_exclusive``: create only if absent (``O_EXCL``; ``If-None-Match: *`` on S3).

Credentials and endpoints come from the environment or fsspec's configuration
(``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ``FSSPEC_S3_*`` ...), as every process of a cluster
has them; nothing here holds state beyond the fsspec filesystem instance.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import stat
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, TypeAlias

import fsspec
from fsspec.implementations.local import LocalFileSystem
from fsspec.spec import AbstractFileSystem

from fleetdata.storage.atomic import copy_file_atomic, write_bytes_atomic

if TYPE_CHECKING:
    from _hashlib import HASH

Signature: TypeAlias = list[int | str]  # [size, mtime_ns] or [size, version]: see the module docstring


# Errors no task can cause by its own data: the disk or quota is full, the folder is read-only.
_STORAGE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}
# The object store did not answer (botocore/aiohttp names; matched by name: neither is imported here).
_UNREACHABLE = {"EndpointConnectionError", "ConnectTimeoutError", "ConnectionClosedError", "ClientConnectorError"}


def storage_failure(exc: BaseException) -> str | None:
    """One line naming what failed when ``exc`` is a failure of the build's own storage (disk
    full, read-only, an object store that does not answer or has no such bucket), else None: a
    task that fails so says nothing about its data, and the build cannot go on."""
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in _STORAGE_ERRNOS:
            where = f" writing {e.filename}" if e.filename else ""
            return f"{e.strerror or os.strerror(e.errno)}{where}"
        if type(e).__name__ in _UNREACHABLE:
            return f"the object store does not answer: {' '.join(str(e).split())}"
        if "NoSuchBucket" in f"{type(e).__name__} {e}":
            return f"no such bucket: {' '.join(str(e).split())}"
    return None


def _chain(exc: BaseException) -> list[BaseException]:
    out: list[BaseException] = []
    seen: set[int] = set()
    link: BaseException | None = exc
    while link is not None and id(link) not in seen:
        seen.add(id(link))
        out.append(link)
        link = link.__cause__ or link.__context__
    return out


def is_remote(location: str | Path) -> bool:
    """True for a URL whose filesystem is not the local disk (``s3://b/x``; not ``file://x``)."""
    text = str(location)
    if "://" not in text or text.startswith("file://"):
        return False
    return not isinstance(fsspec.core.url_to_fs(text)[0], LocalFileSystem)


def local_path(location: str | Path) -> Path:
    """A local location (path or ``file://`` URL) as an absolute Path."""
    text = str(location)
    return Path(fsspec.core.url_to_fs(text)[1] if text.startswith("file://") else text).absolute()


def object_signature(info: dict[str, Any]) -> Signature:
    """The signature of an object from its fsspec ``info`` / ``find(detail=True)`` entry."""
    version = info.get("VersionId") or info.get("ETag") or info.get("etag") or info.get("generation")
    if version is None:  # a filesystem with none of them: its modification time
        version = str(info.get("mtime") or info.get("LastModified") or info.get("updated") or "")
    return [int(info.get("size") or 0), str(version)]


def file_signature(path: Path | str) -> Signature | None:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return [st.st_size, st.st_mtime_ns]


class Store:
    """A root location (see the module docstring); ``url`` is how it is named in messages."""

    def __init__(self, location: str | Path):
        if is_remote(location):
            self.fs, self._root = fsspec.core.url_to_fs(str(location))
            self._root = self._root.rstrip("/")
            self.local: Path | None = None
            self.url = f"{_protocol(self.fs)}://{self._root}"
        else:
            self.fs = None
            self.local = local_path(location)
            self.url = str(self.local)

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    def full(self, rel: str) -> str:
        """The fsspec path (no protocol) or local path of ``rel``."""
        return str(self.local / rel) if self.local is not None else f"{self._root}/{rel}"

    def url_of(self, rel: str) -> str:
        return f"{self.url}/{rel}"

    def exists(self, rel: str) -> bool:
        return (self.local / rel).is_file() if self.local is not None else self.fs.isfile(self.full(rel))

    def signature(self, rel: str) -> Signature | None:
        if self.local is not None:
            return file_signature(os.path.join(self.local, rel))  # str, not Path: called per artefact
        try:
            return object_signature(self.fs.info(self.full(rel)))
        except FileNotFoundError:
            return None

    def read_bytes(self, rel: str) -> bytes:
        """Raises FileNotFoundError when absent."""
        if self.local is None:
            data: bytes = self.fs.cat_file(self.full(rel))
            return data
        with open(os.path.join(self.local, rel), "rb") as fh:
            return fh.read()

    def write_bytes(self, rel: str, data: bytes) -> None:
        if self.local is not None:
            write_bytes_atomic(data, self.local / rel)
        else:
            self.fs.pipe_file(self.full(rel), data)

    def create_exclusive(self, rel: str, data: bytes) -> bool:
        """Write ``data`` only if ``rel`` is absent; False if it exists."""
        try:
            if self.local is not None:
                (self.local / rel).parent.mkdir(parents=True, exist_ok=True)
                with open(self.local / rel, "xb") as fh:
                    fh.write(data)
            else:
                with self.fs.open(self.full(rel), "xb") as fh:
                    fh.write(data)
        except FileExistsError:
            return False
        return True

    def put_file(self, local: Path, rel: str) -> Signature | None:
        """Publish the local file ``local`` at ``rel``; returns its new signature (None only if
        something removed it meanwhile)."""
        if self.local is not None:
            target = self.local / rel
            if Path(local).absolute() != target:
                copy_file_atomic(local, target)
            return file_signature(target)
        self.fs.put_file(str(local), self.full(rel))
        return self.signature(rel)

    def get_file(self, rel: str, local: Path) -> None:
        """Copy ``rel`` to the local path ``local`` (its folders made)."""
        Path(local).parent.mkdir(parents=True, exist_ok=True)
        if self.local is not None:
            shutil.copyfile(self.local / rel, local)
        else:
            self.fs.get_file(self.full(rel), str(local))

    def get_files(self, rels: list[str], local_root: Path) -> None:
        """Copy each of ``rels`` to ``local_root / rel`` (concurrently on an object store)."""
        if self.local is not None:
            for rel in rels:
                self.get_file(rel, local_root / rel)
        elif rels:
            for rel in rels:
                (local_root / rel).parent.mkdir(parents=True, exist_ok=True)
            self.fs.get([self.full(r) for r in rels], [str(local_root / r) for r in rels])

    def put_files(self, local_root: Path, rels: list[str]) -> dict[str, Signature | None]:
        """Publish ``local_root / rel`` at each ``rel`` (each one atomically); their signatures."""
        if self.local is not None:
            return {rel: self.put_file(local_root / rel, rel) for rel in rels}
        if rels:
            self.fs.put([str(local_root / r) for r in rels], [self.full(r) for r in rels])
        return {rel: self.signature(rel) for rel in rels}

    def sha256(self, rel: str) -> str:
        """The content hash of ``rel``, read in 1 MiB blocks."""
        h = hashlib.sha256()
        opener = open(self.local / rel, "rb") if self.local is not None else self.fs.open(self.full(rel), "rb")
        with opener as fh:
            hash_stream(h, fh)
        return h.hexdigest()

    def rm(self, rel: str) -> None:
        if self.local is not None:
            (self.local / rel).unlink(missing_ok=True)
        elif self.fs.isfile(self.full(rel)):
            self.fs.rm_file(self.full(rel))

    def find(self, prefix: str = "") -> dict[str, Signature]:
        """Every file under ``prefix`` (relative to the root; "" for all): rel path -> signature."""
        if self.local is not None:
            lead = f"{prefix.rstrip('/')}/" if prefix else ""
            return {lead + rel: sig for rel, sig in _local_tree(self.local / prefix if prefix else self.local)}
        base = self.full(prefix) if prefix else self._root
        if not self.fs.exists(base):
            return {}
        found = self.fs.find(base, detail=True)
        return {
            name[len(self._root) + 1 :]: object_signature(info)
            for name, info in sorted(found.items())
            if info.get("type", "file") == "file"
        }

    def top_level_files(self) -> list[str]:
        """The names of the files directly under the root."""
        if self.local is not None:
            return sorted(p.name for p in self.local.iterdir() if p.is_file()) if self.local.is_dir() else []
        if not self.fs.exists(self._root):
            return []
        return sorted(e["name"].rsplit("/", 1)[-1] for e in self.fs.ls(self._root, detail=True) if e["type"] == "file")


def _local_tree(base: Path) -> list[tuple[str, Signature]]:
    """(path relative to ``base``, signature) of every file under ``base``, in the order of
    sorted Paths. os.walk and plain strings: rglob and Path methods cost several times
    more at a build's hundreds of thousands of files."""
    if not base.is_dir():
        return []
    found: list[tuple[tuple[str, ...], str]] = []
    for folder, _, names in os.walk(base):
        rel = os.path.relpath(folder, base)
        parts = () if rel == "." else tuple(rel.split(os.sep))
        found += [(parts + (n,), os.path.join(folder, n)) for n in names]
    out: list[tuple[str, Signature]] = []
    for parts, path in sorted(found):
        try:
            st = os.stat(path)
        except OSError:
            continue  # gone meanwhile, or a broken link: not a file
        if stat.S_ISREG(st.st_mode):
            out.append(("/".join(parts), [st.st_size, st.st_mtime_ns]))
    return out


def _protocol(fs: AbstractFileSystem) -> str:
    return fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]


def tree_files(location: str) -> tuple[AbstractFileSystem, str, dict[str, dict[str, Any]]]:
    """A remote file or folder's files: (fs, its path, {relative name ("" for the file itself):
    fsspec info}); no files when absent."""
    fs, path = fsspec.core.url_to_fs(location)
    path = path.rstrip("/")
    try:
        found = fs.find(path, detail=True, withdirs=False)
    except FileNotFoundError:
        found = {}
    files = {name[len(path) + 1 :]: info for name, info in found.items() if info.get("type", "file") == "file"}
    if not files and fs.isfile(path):
        files = {"": fs.info(path)}
    return fs, path, files


def tree_signature(location: str | Path) -> str | None:
    """A digest of a file or folder's signatures (names, sizes, mtimes or versions): changes
    whenever a file is added, removed or rewritten; None when nothing is there."""
    if is_remote(location):
        return files_signature(tree_files(str(location))[2])
    path = local_path(location)
    if path.is_file():
        sig = file_signature(path)
        entries = [["", *sig]] if sig is not None else []
    else:
        entries = [[rel, *sig] for rel, sig in _local_tree(path)]
    return _signature_digest(entries) if entries else None


def files_signature(files: dict[str, dict[str, Any]]) -> str | None:
    """:func:`tree_signature` of a remote tree from its files' fsspec infos (relative name ->
    info, as :func:`tree_files` gives them); None for no files."""
    entries = [[name, *object_signature(files[name])] for name in sorted(files, key=posix_order)]
    return _signature_digest(entries) if entries else None


def _signature_digest(entries: list[list[int | str]]) -> str:
    """The digest of a tree's [name, *signature] entries, in the order of sorted local Paths."""
    return hashlib.sha256(repr(entries).encode()).hexdigest()


def posix_order(name: str) -> list[str]:
    """Sort key putting relative posix names in the order of sorted local Paths (by component:
    ``a/b`` before ``a.txt``), so remote and local trees list alike."""
    return name.split("/")


def hash_stream(h: HASH, fh: BinaryIO) -> None:
    """Feed the open binary file ``fh`` into the hash ``h`` in 1 MiB blocks."""
    while block := fh.read(1 << 20):
        h.update(block)


def fetch_tree(location: str, dest: Path) -> Path:
    """Copy a remote file or folder to the local path ``dest``; returns ``dest``. Raises
    FileNotFoundError when nothing is there."""
    fs, path, files = tree_files(location)
    if not files:
        raise FileNotFoundError(location)
    for name in sorted(files):
        target = dest / name if name else dest
        target.parent.mkdir(parents=True, exist_ok=True)
        fs.get_file(f"{path}/{name}" if name else path, str(target))
    return dest
