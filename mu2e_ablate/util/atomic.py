"""Atomic file writes: a reader sees the old file or the new one, never half of one.

``write_text_atomic`` replaces one file. ``write_files_atomic`` replaces several files of one
directory as one unit (a table's CSV and its LaTeX): each is written into a hidden pending
directory, an empty commit marker then marks the set complete, and only then are the files
renamed into place. A process killed before the marker leaves the old files; one killed
among the renames leaves a marked pending directory that ``recover_pending`` finishes. A
reader that calls ``recover_pending`` first sees all old or all new files.

Every text written is ``util.redact``-ed first: no storage password reaches a file.

``clean_stale_temps`` removes what killed writers leave behind: ``write_text_atomic`` temps
and pending directories. A leftover is stale when the pid in its name is not alive on this
host and it is older than ``min_age_s``: the results tree may be shared with writers on other
hosts, whose pids mean nothing here, and whose writes last far less than that age.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path

from mu2e_ablate.util.redact import redact

PENDING_PREFIX = ".pending-"
COMMIT_MARKER = "commit"  # inside a pending directory, beside its ``files`` directory
PENDING_FILES = "files"
STALE_AGE_S = 60.0

_TEMP_NAME = re.compile(r"^\..+\.(\d+)\.tmp$")  # write_text_atomic's .<name>.<pid>.tmp
_PENDING_NAME = re.compile(rf"^{re.escape(PENDING_PREFIX)}(\d+)-")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temp file in the same directory, fsync and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as handle:
            handle.write(redact(text))  # no storage password reaches a file (util.redact)
            handle.flush()
            os.fsync(handle.fileno())
        tmp.replace(path)
    finally:  # a failed write (a full disk, say) leaves no temp file behind
        tmp.unlink(missing_ok=True)


def write_files_atomic(files: Mapping[Path, str]) -> None:
    """Write several files of one directory (path -> text) so that, after ``recover_pending``,
    a reader sees all of them old or all of them new, even if this process is killed midway.

    Pending directories of earlier killed writers in that directory are settled first, so
    their files cannot land on top of these. A failure before the commit point (a full disk,
    say) removes the pending directory and leaves the old files; one after it leaves the
    marked pending directory for ``recover_pending`` to finish."""
    targets = {Path(path): text for path, text in files.items()}
    if not targets:
        return
    directory = _one_directory(targets)
    directory.mkdir(parents=True, exist_ok=True)
    recover_pending(directory)
    pending = Path(tempfile.mkdtemp(prefix=f"{PENDING_PREFIX}{os.getpid()}-", dir=directory))
    try:
        _stage(pending, targets)
    except BaseException:
        shutil.rmtree(pending, ignore_errors=True)
        raise
    _roll_forward(pending, directory)


def recover_pending(directory: Path, *, min_age_s: float = STALE_AGE_S) -> list[Path]:
    """Settle the pending directories that ``write_files_atomic`` left in ``directory``: finish
    the renames of each with a commit marker (roll forward, whoever its writer), remove each
    without one whose writer is gone (roll back; see the module docstring). Returns the
    pending directories removed."""
    directory = Path(directory)
    settled: list[Path] = []
    for pending in _pending_dirs(directory):
        if (pending / COMMIT_MARKER).exists():
            _roll_forward(pending, directory)
        elif _writer_gone(pending, min_age_s):
            shutil.rmtree(pending, ignore_errors=True)
        else:
            continue
        settled.append(pending)
    return settled


def clean_stale_temps(directory: Path, *, min_age_s: float = STALE_AGE_S) -> list[Path]:
    """Remove, anywhere under ``directory`` (symlinks not followed), the ``write_text_atomic``
    temps of writers that are gone, and settle pending directories with ``recover_pending``.
    A live process's temp stays. Returns the temps and pending directories removed."""
    removed: list[Path] = []
    for root, dirs, names in os.walk(directory):  # os.walk does not descend into symlinks
        here = Path(root)
        removed += recover_pending(here, min_age_s=min_age_s)
        dirs[:] = [d for d in dirs if not d.startswith(PENDING_PREFIX)]
        removed += [p for p in _stale_temps(here, names, min_age_s) if _unlink(p)]
    return removed


def _one_directory(targets: Mapping[Path, str]) -> Path:
    """The one directory of all ``targets``; a set spanning directories cannot be one unit."""
    parents = {path.parent for path in targets}
    if len(parents) != 1:
        raise ValueError(f"write_files_atomic writes one directory, got {sorted(parents)}")
    return parents.pop()


def _stage(pending: Path, targets: Mapping[Path, str]) -> None:
    """Write every file into ``pending/files``, durably, then the commit marker: once the
    marker's entry is synced the set is committed."""
    staged = pending / PENDING_FILES
    staged.mkdir()
    for path, text in targets.items():
        _write_synced(staged / path.name, text)
    _fsync_dir(staged)
    _write_synced(pending / COMMIT_MARKER, "")
    _fsync_dir(pending)


def _roll_forward(pending: Path, directory: Path) -> None:
    """Rename what is left in a committed pending directory into ``directory``, then remove
    it. Safe to repeat and to run beside another process finishing the same directory."""
    staged = pending / PENDING_FILES
    for entry in _entries(staged):
        try:
            os.replace(entry, directory / entry.name)
        except FileNotFoundError:  # another process moved it first
            pass
    _fsync_dir(directory)
    # The marker goes last: without it a pending directory is rolled back, and by now
    # nothing is left in it to lose.
    shutil.rmtree(staged, ignore_errors=True)
    (pending / COMMIT_MARKER).unlink(missing_ok=True)
    shutil.rmtree(pending, ignore_errors=True)


def _entries(directory: Path) -> list[Path]:
    try:
        return sorted(directory.iterdir())
    except FileNotFoundError:
        return []


def _pending_dirs(directory: Path) -> list[Path]:
    """The pending directories directly in ``directory`` (not symlinks to one)."""
    return [
        p
        for p in _entries(directory)
        if _PENDING_NAME.match(p.name) and p.is_dir() and not p.is_symlink()
    ]


def _stale_temps(root: Path, names: list[str], min_age_s: float) -> list[Path]:
    """The write_text_atomic temps among ``names`` in ``root`` whose writer is gone."""
    return [
        root / name
        for name in names
        if _TEMP_NAME.match(name)
        and not (root / name).is_symlink()
        and _writer_gone(root / name, min_age_s)
    ]


def _writer_gone(path: Path, min_age_s: float) -> bool:
    """Whether the process named by the pid in ``path``'s name is gone and ``path`` is older
    than ``min_age_s``; a name without a pid is someone else's file, never gone."""
    match = _TEMP_NAME.match(path.name) or _PENDING_NAME.match(path.name)
    if match is None:
        return False
    try:
        age = time.time() - path.lstat().st_mtime
    except FileNotFoundError:
        return False
    return age >= min_age_s and not _pid_alive(int(match.group(1)))


def _pid_alive(pid: int) -> bool:
    """Whether ``pid`` is a live process on this host (signal 0 probes without signalling)."""
    if pid <= 0:  # 0 and negatives name process groups, not one writer
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, under another user
        return True
    except (OverflowError, ValueError):  # beyond any pid this host can have
        return False
    return True


def _unlink(path: Path) -> bool:
    """Remove ``path``; False if it was already gone (its writer renamed it, say)."""
    try:
        path.unlink()
    except FileNotFoundError:
        return False
    return True


def _write_synced(path: Path, text: str) -> None:
    with open(path, "w") as handle:
        handle.write(redact(text))  # no storage password reaches a file (util.redact)
        handle.flush()
        os.fsync(handle.fileno())


def _fsync_dir(directory: Path) -> None:
    """Make the entries of ``directory`` (creations, renames) durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
