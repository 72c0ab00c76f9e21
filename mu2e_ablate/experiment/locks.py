"""Per-run lock, so two sweeps never train the same run at once.

The lock is ``flock(LOCK_EX | LOCK_NB)`` on ``<run dir>/.lock``: taking it is one atomic
step in the kernel, and the kernel drops it when its owner dies (kill -9 included), so
there is no "is it stale?" guess and no separate "break it" step for two processes to race
through. The file holds the owner's host, pid and start time, for the message a second
process gets. The owner deletes the file when it releases the lock; a process that locked
a file which was deleted meanwhile (it opened the old one) sees that the path now names
another file and tries again, so two owners can never hold the lock at once.

On a shared file system the lock needs the file system's own locking: Linux maps flock to
NFS byte-range locks (NFSv4 and v3 with lockd), whose leases a dead client loses.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path


class RunLocked(RuntimeError):
    """Another live process holds the run's lock."""


class RunLock:
    """Context manager holding ``directory/.lock``; raises ``RunLocked`` if a live owner has it."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / ".lock"
        self._fd: int | None = None

    @property
    def owner_tag(self) -> str:
        """``<host>-<pid>``: names this owner's own temporary files (a partial model, say)."""
        return f"{socket.gethostname()}-{os.getpid()}"

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise RunLocked(
                    f"run {self.path.parent.name} is being trained by another process "
                    f"({self._owner()}): let it finish; the lock ({self.path}) goes when that process ends"
                ) from None
            try:
                same_file = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same_file = False
            if not same_file:  # its owner released and removed it after we opened it
                os.close(fd)
                continue
            owner = json.dumps(
                {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time()}
            )
            os.ftruncate(fd, 0)
            os.pwrite(fd, owner.encode(), 0)
            self._fd = fd
            return
        raise RunLocked(
            f"could not take the lock {self.path}: it was replaced 100 times while trying"
        )

    def _owner(self) -> str:
        try:
            owner = json.loads(self.path.read_text())
            return f"pid {owner['pid']} on {owner['host']}"
        except (OSError, ValueError, KeyError, TypeError):
            return "owner unknown"

    def release(self) -> None:
        if self._fd is None:
            return
        # Remove the file while still holding the lock (see the module docstring), then unlock.
        self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
