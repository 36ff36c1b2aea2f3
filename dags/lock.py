"""One build at a time per build: a lock on ``BUILD/.lock`` held for the whole build.

In a local folder the lock is ``fcntl.flock`` on an open file, so the kernel releases it when the
holder exits, even on SIGKILL: no stale lock to clean up. The holder writes its pid into the file
so a second build can name it. On an object store (:class:`ObjectLock`) it is an object created
only if absent (``If-None-Match``), naming its holder's host and pid and removed on release; one
left by a killed build on this host is taken over, one from another host must be deleted by hand
(the error says so). A second build into the same build fails at once with :class:`BuildLocked`.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path

from fleetdata.storage.store import Store

LOCK_NAME = ".lock"


class BuildLocked(RuntimeError):
    """Another live process holds the build folder's lock."""


class BuildLock:
    """Context manager holding ``root/.lock`` exclusively (see the module docstring)."""

    def __init__(self, root: Path):
        self.path = Path(root) / LOCK_NAME
        self._fd: int | None = None

    def __enter__(self) -> BuildLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise BuildLocked(
                f"{self.path.parent}: another build (pid {holder}) is writing this build folder; "
                f"wait for it to finish or use another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


class ObjectLock:
    """Context manager holding ``.lock`` in an object-store build (see the module docstring)."""

    def __init__(self, store: Store):
        self.store = store
        self.host, self.pid = socket.gethostname(), os.getpid()

    def __enter__(self) -> ObjectLock:
        me = json.dumps({"host": self.host, "pid": self.pid, "since": round(time.time())}).encode()
        if self.store.create_exclusive(LOCK_NAME, me):
            return self
        try:
            holder = json.loads(self.store.read_bytes(LOCK_NAME))
        except (OSError, ValueError):
            holder = {}
        if holder.get("host") == self.host and not _alive(holder.get("pid")):
            self.store.rm(LOCK_NAME)  # its build was killed on this host
            if self.store.create_exclusive(LOCK_NAME, me):
                return self
        raise BuildLocked(
            f"{self.store.url}: another build (host {holder.get('host', '?')}, pid {holder.get('pid', '?')}) "
            f"is writing this build; wait for it to finish or use another --out "
            f"(if that build is dead, delete {self.store.url_of(LOCK_NAME)})"
        )

    def __exit__(self, *exc) -> None:
        self.store.rm(LOCK_NAME)


def _alive(pid) -> bool:
    if not isinstance(pid, int):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def build_lock(store: Store) -> BuildLock | ObjectLock:
    """The lock of the build at ``store``: a file lock locally, an object lock on an object store."""
    return BuildLock(store.local) if store.local is not None else ObjectLock(store)
