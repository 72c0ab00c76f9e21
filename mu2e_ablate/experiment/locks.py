"""Per-run lock, so two processes never train the same run at once, and the second waits
for the first (runs started apart that share a ceiling, say: one trains it, the others wait
and then read its record).

The lock is ``flock(LOCK_EX | LOCK_NB)`` on ``<run dir>/.lock``: taking it is one atomic
step in the kernel, and the kernel drops it when its owner dies (kill -9 included), so
there is no "is it stale?" guess and no separate "break it" step for two processes to race
through. The file holds the owner's host, pid and start time, for the messages of the
others. The owner deletes the file when it releases the lock; a process that locked a file
which was deleted meanwhile (it opened the old one) sees that the path now names another
file and tries again, so two owners can never hold the lock at once.

A process that finds the lock held tries again every ``POLL_S`` seconds, with a progress
line (``util.progress``: a plain line every few seconds in a log), for at most
``MU2E_LOCK_WAIT_S`` seconds (``DEFAULT_LOCK_WAIT_S`` when unset; 0 refuses at once); then
``RunLocked``. The ceiling is not how long a run takes: a dead owner frees the lock at
once, so only an owner that hangs makes a waiter reach it.

On a shared file system the lock needs the file system's own locking: Linux maps flock to
NFS byte-range locks (NFSv4 and v3 with lockd), whose leases a dead client loses.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import socket
import sys
import time
from pathlib import Path

from mu2e_ablate.config.bounds import ConfigError, shown

LOCK_WAIT_ENV = "MU2E_LOCK_WAIT_S"
"""Environment variable: the longest a process waits for another one's run lock [s]."""
DEFAULT_LOCK_WAIT_S = 6 * 3600.0
"""``MU2E_LOCK_WAIT_S`` when unset [s]: 9 times the whole paper table from an empty results
dir (40 min on 2 cores, docs/performance.md), far beyond any one run of it on a loaded
machine, so only an owner that hangs makes a waiter reach it."""
POLL_S = 0.5
"""Seconds between two attempts of a waiting process: the lock is free this long at most
before a waiter notices (flock has no timeout of its own)."""


class RunLocked(RuntimeError):
    """Another live process holds the run's lock (and did not release it within the wait)."""


class LockWaitInvalid(ConfigError, RunLocked):
    """``MU2E_LOCK_WAIT_S`` is no number of seconds >= 0: bad input (a ``ConfigError``) that
    the lock finds inside a run's job, which reports it as it does a held lock
    (``experiment.app``): one line and exit 2 for a run, a warning and a missing run in a sweep."""


def lock_wait_s() -> float:
    """The longest wait for a held run lock [s]: ``$MU2E_LOCK_WAIT_S``, else
    ``DEFAULT_LOCK_WAIT_S``.

    Raises:
        LockWaitInvalid: the variable is set to anything but a finite number >= 0.
    """
    value = os.environ.get(LOCK_WAIT_ENV, "").strip()
    if not value:
        return DEFAULT_LOCK_WAIT_S
    try:
        seconds = float(value)
    except ValueError:
        seconds = math.nan
    if not (math.isfinite(seconds) and seconds >= 0):
        raise LockWaitInvalid(
            f"{LOCK_WAIT_ENV}={shown(value)} is invalid: accepted a number of seconds >= 0 "
            f"(0: refuse a run another process holds at once), or {LOCK_WAIT_ENV} unset "
            f"({DEFAULT_LOCK_WAIT_S:.0f} s)"
        )
    return seconds


class RunLock:
    """Context manager holding ``directory/.lock``, waiting at most ``wait_s`` seconds
    (None: ``lock_wait_s()``) for another process that holds it; then ``RunLocked``."""

    def __init__(self, directory: Path, wait_s: float | None = None) -> None:
        self.path = Path(directory) / ".lock"
        self.wait_s = wait_s
        self._fd: int | None = None

    @property
    def owner_tag(self) -> str:
        """``<host>-<pid>``: names this owner's own temporary files (a partial model, say)."""
        return f"{socket.gethostname()}-{os.getpid()}"

    def acquire(self) -> None:
        limit_s = lock_wait_s() if self.wait_s is None else self.wait_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self._take():
            return
        if limit_s <= 0:
            raise self._held()
        self._wait(limit_s)

    def _take(self) -> bool:
        """Take the lock if no live process holds it; False if one does."""
        for _ in range(100):
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return False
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
            return True
        raise RunLocked(
            f"could not take the lock {self.path}: it was replaced 100 times while trying"
        )

    def _wait(self, limit_s: float) -> None:
        """Try again every ``POLL_S`` until the lock is taken or ``limit_s`` seconds have
        passed (then ``RunLocked``), showing how long it has waited and for whom."""
        from mu2e_ablate.util.progress import progress_bar

        run = self.path.parent.name
        print(
            f"mu2e-ablate: run {run} is being trained by another process ({self._owner()}): "
            f"waiting for it (at most {limit_s:.0f} s, {LOCK_WAIT_ENV})",
            file=sys.stderr,
            flush=True,
        )
        start = time.monotonic()
        with progress_bar(math.ceil(limit_s), f"run {run}: waited for its lock [s]") as bar:
            while True:
                waited = time.monotonic() - start
                if waited >= limit_s:
                    raise self._held(waited)
                time.sleep(min(POLL_S, limit_s - waited))
                if self._take():
                    break
                bar.set(int(time.monotonic() - start), held_by=self._owner())
        print(
            f"run {run}: took its lock after waiting {time.monotonic() - start:.0f} s",
            file=sys.stderr,
            flush=True,
        )

    def _held(self, waited_s: float | None = None) -> RunLocked:
        waited = "" if waited_s is None else f" after waiting {waited_s:.0f} s"
        return RunLocked(
            f"run {self.path.parent.name} is being trained by another process "
            f"({self._owner()}): refused{waited} ({LOCK_WAIT_ENV}); let it finish: the lock "
            f"({self.path}) goes when that process ends"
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
