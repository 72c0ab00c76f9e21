"""A table's CSV and LaTeX are replaced as a pair, even across a kill; leftovers get removed."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mu2e_ablate.util import atomic
from mu2e_ablate.util.atomic import (
    COMMIT_MARKER,
    PENDING_PREFIX,
    clean_stale_temps,
    recover_pending,
    write_files_atomic,
    write_text_atomic,
)

NEW = {"ablation.csv": "new csv\n", "ablation.tex": "new tex\n"}
OLD = {"ablation.csv": "old csv\n", "ablation.tex": "old tex\n"}
TORN = {"ablation.csv": "new csv\n", "ablation.tex": "old tex\n"}  # a kill among the renames


def _old_pair(directory: Path) -> dict[Path, str]:
    """The table's two files with old contents; returns the new contents to write over them."""
    write_text_atomic(directory / "ablation.csv", "old csv\n")
    write_text_atomic(directory / "ablation.tex", "old tex\n")
    return {directory / name: text for name, text in NEW.items()}


def _contents(directory: Path) -> dict[str, str]:
    return {name: (directory / name).read_text() for name in NEW}


def _pending(directory: Path) -> list[Path]:
    return sorted(directory.glob(f"{PENDING_PREFIX}*"))


def _dead_pid() -> int:
    """The pid of a child that has exited and been reaped: no process has it now."""
    child = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    return int(child.stdout)


def _age(path: Path, seconds: float = 3600.0) -> None:
    """Backdate ``path``'s mtime, past the age a leftover must reach to count as stale."""
    stamp = path.lstat().st_mtime - seconds
    os.utime(path, (stamp, stamp), follow_symlinks=False)


def _die_after_renames(monkeypatch: pytest.MonkeyPatch, renames: int) -> None:
    """Make the process 'die' (raise) at the rename after the first ``renames`` of them."""
    real, done = os.replace, []

    def replace(src: os.PathLike[str] | str, dst: os.PathLike[str] | str) -> None:
        if len(done) == renames:
            raise KeyboardInterrupt("killed")
        done.append(src)
        real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", replace)


def test_write_files_atomic_replaces_the_pair_and_leaves_nothing(tmp_path: Path) -> None:
    write_files_atomic(_old_pair(tmp_path))
    assert _contents(tmp_path) == NEW
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(NEW)


def test_a_kill_between_the_renames_is_rolled_forward(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    files = _old_pair(tmp_path)
    _die_after_renames(monkeypatch, renames=1)
    with pytest.raises(KeyboardInterrupt):
        write_files_atomic(files)
    monkeypatch.undo()
    assert _contents(tmp_path) == TORN
    (pending,) = _pending(tmp_path)
    assert (pending / COMMIT_MARKER).exists()
    assert recover_pending(tmp_path) == [pending]
    assert _contents(tmp_path) == NEW and not _pending(tmp_path)


def test_a_failure_before_the_marker_leaves_the_old_pair(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    files = _old_pair(tmp_path)
    real = atomic._write_synced

    def die_at_marker(path: Path, text: str) -> None:
        if path.name == COMMIT_MARKER:
            raise KeyboardInterrupt("killed")
        real(path, text)

    monkeypatch.setattr(atomic, "_write_synced", die_at_marker)
    with pytest.raises(KeyboardInterrupt):
        write_files_atomic(files)
    monkeypatch.undo()
    recover_pending(tmp_path, min_age_s=0)
    assert _contents(tmp_path) == OLD
    assert not _pending(tmp_path)


_CHILD = """
import os, sys
from pathlib import Path
from mu2e_ablate.util import atomic

directory, point = Path(sys.argv[1]), sys.argv[2]
real_write, real_replace = atomic._write_synced, os.replace

def write(path, text):
    if point == "staging" and path.name == "ablation.tex":
        os._exit(9)
    if point == "marker" and path.name == atomic.COMMIT_MARKER:
        os._exit(9)  # killed: no cleanup, no finally
    real_write(path, text)

def replace(src, dst):
    real_replace(src, dst)
    if point == "renames":
        os._exit(9)

atomic._write_synced, os.replace = write, replace
atomic.write_files_atomic({directory / "ablation.csv": "new csv\\n", directory / "ablation.tex": "new tex\\n"})
"""


@pytest.mark.parametrize(
    ("point", "at_death", "expected"),
    [("staging", OLD, OLD), ("marker", OLD, OLD), ("renames", TORN, NEW)],
)
def test_a_real_kill_is_settled_by_recover_pending(
    tmp_path: Path, point: str, at_death: dict[str, str], expected: dict[str, str]
) -> None:
    """A child process really dies (``os._exit``) while staging the pair, at the marker or
    after the first rename; a reader that recovers first sees the old pair or the new pair,
    never one of each."""
    _old_pair(tmp_path)
    child = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_CHILD), str(tmp_path), point],
        capture_output=True,
        text=True,
    )
    assert child.returncode == 9, child.stderr
    assert _contents(tmp_path) == at_death
    (pending,) = _pending(tmp_path)
    _age(pending)
    assert recover_pending(tmp_path) == [pending]
    assert _contents(tmp_path) == expected and not _pending(tmp_path)


def test_write_files_atomic_settles_an_earlier_commit_first(tmp_path: Path) -> None:
    """A killed writer's committed pair is finished before this one, never renamed over it."""
    files = _old_pair(tmp_path)
    earlier = tmp_path / f"{PENDING_PREFIX}{_dead_pid()}-aaaa"
    (earlier / "files").mkdir(parents=True)
    (earlier / "files" / "ablation.tex").write_text("earlier tex\n")
    (earlier / COMMIT_MARKER).write_text("")
    write_files_atomic(files)
    assert _contents(tmp_path) == NEW and not _pending(tmp_path)


def test_a_full_disk_leaves_no_pending_dir_and_the_old_pair(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    files = _old_pair(tmp_path)

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(OSError) as failure:
        write_files_atomic(files)
    monkeypatch.undo()
    assert failure.value.errno == errno.ENOSPC
    assert not _pending(tmp_path)
    assert _contents(tmp_path) == OLD
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(NEW)


def test_write_files_atomic_refuses_two_directories(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="one directory"):
        write_files_atomic({tmp_path / "a.csv": "", tmp_path / "sub" / "a.tex": ""})


def test_clean_stale_temps_removes_the_dead_and_keeps_the_live(tmp_path: Path) -> None:
    dead, live = _dead_pid(), os.getpid()
    sub = tmp_path / "runs" / "r1"
    sub.mkdir(parents=True)
    stale = sub / f".record.json.{dead}.tmp"
    alive = sub / f".record.json.{live}.tmp"
    fresh = tmp_path / f".ablation.csv.{dead}.tmp"  # dead writer, but younger than min_age_s
    foreign = tmp_path / ".notes.tmp"  # no pid: not a write_text_atomic temp
    for path in (stale, alive, fresh, foreign):
        path.write_text("partial")
    for path in (stale, alive, foreign):
        _age(path)
    outside = tmp_path.parent / f"{tmp_path.name}-outside"
    outside.mkdir()
    beyond_link = outside / f".x.{dead}.tmp"
    beyond_link.write_text("partial")
    _age(beyond_link)
    (tmp_path / "linked").symlink_to(outside, target_is_directory=True)
    named_like_one = tmp_path / f".y.{dead}.tmp"  # a symlink: write_text_atomic makes none
    named_like_one.symlink_to(beyond_link)
    _age(named_like_one)

    assert clean_stale_temps(tmp_path) == [stale]
    assert not stale.exists()
    assert alive.exists() and fresh.exists() and foreign.exists() and beyond_link.exists()
    assert named_like_one.is_symlink()
    assert clean_stale_temps(tmp_path, min_age_s=0) == [fresh]


def test_clean_stale_temps_settles_pending_dirs(tmp_path: Path) -> None:
    dead = _dead_pid()
    sub = tmp_path / "tables"
    sub.mkdir()
    _old_pair(sub)
    committed = sub / f"{PENDING_PREFIX}{dead}-aaaa"
    (committed / "files").mkdir(parents=True)
    (committed / "files" / "ablation.csv").write_text("new csv\n")
    (committed / "files" / "ablation.tex").write_text("new tex\n")
    (committed / COMMIT_MARKER).write_text("")
    unmarked = sub / f"{PENDING_PREFIX}{dead}-bbbb"
    (unmarked / "files").mkdir(parents=True)
    (unmarked / "files" / "ablation.csv").write_text("newer csv\n")
    in_progress = sub / f"{PENDING_PREFIX}{os.getpid()}-cccc"
    (in_progress / "files").mkdir(parents=True)
    for path in (committed, unmarked, in_progress):
        _age(path)

    assert sorted(clean_stale_temps(tmp_path)) == [committed, unmarked]
    assert _contents(sub) == NEW
    assert _pending(sub) == [in_progress]  # a live writer's unmarked write is left alone
