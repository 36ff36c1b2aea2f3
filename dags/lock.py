"""One build at a time per build folder: an OS file lock on ``BUILD/.lock`` held for the whole build.

The lock is ``fcntl.flock`` on an open file, so the kernel releases it when the holder exits, even
on SIGKILL: no stale lock to clean up. The holder writes its pid into the file so a second build
can name it. A second build into the same folder fails at once with :class:`BuildLocked`.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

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
