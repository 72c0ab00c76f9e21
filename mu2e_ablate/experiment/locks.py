"""Per-run lock, so two sweeps never train the same run at once.

The lock is a file created with O_CREAT | O_EXCL (atomic on POSIX file systems, NFS v3+
included) holding the owner's host, pid and start time. A lock is stale, and is broken,
when its owner is on this host and no longer alive, or when it is older than
``STALE_AFTER_S`` (an owner on another host that died without cleaning up).
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

STALE_AFTER_S = 6 * 3600.0


class RunLocked(RuntimeError):
    """Another live process holds the run's lock."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _is_stale(path: Path) -> bool:
    try:
        owner = json.loads(path.read_text())
        host, pid, started = owner["host"], int(owner["pid"]), float(owner["started"])
    except (OSError, ValueError, KeyError, TypeError):
        # Unreadable: a writer died between create and write, or it is being written now.
        return time.time() - path.stat().st_mtime > 60.0
    if host == socket.gethostname() and not _alive(pid):
        return True
    return time.time() - started > STALE_AFTER_S


class RunLock:
    """Context manager holding ``directory/.lock``; raises ``RunLocked`` if a live owner has it."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / ".lock"

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    stale = _is_stale(self.path)
                except FileNotFoundError:
                    continue  # released meanwhile: try again
                if not stale:
                    raise RunLocked(
                        f"run {self.path.parent.name} is being trained by another process ({self.path}): "
                        "let it finish, or delete the lock file if that process is gone"
                    ) from None
                self.path.unlink(missing_ok=True)
                continue
            with os.fdopen(fd, "w") as handle:
                json.dump(
                    {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time()},
                    handle,
                )
            return
        raise RunLocked(f"could not take the lock {self.path}")

    def release(self) -> None:
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
