"""The per-run lock (``experiment.locks.RunLock``): one owner at a time, a dead owner's lock
goes with it (the kernel drops a flock when its process dies, kill -9 included), and a second
process waits for a live owner (at most ``MU2E_LOCK_WAIT_S``), saying so, then takes it.

Every wait is on a condition (a line on a pipe, a queue item, an event) with a generous
ceiling, never a sleep that a loaded machine could outlast."""

from __future__ import annotations

import fcntl
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.experiment.locks import LOCK_WAIT_ENV, LockWaitInvalid, RunLock, RunLocked

CEILING_S = 300  # a generous ceiling for every wait: only a hung child reaches it

HOLDER = """
import sys, time
from pathlib import Path
from mu2e_ablate.experiment.locks import RunLock
lock = RunLock(Path(sys.argv[1]))
lock.acquire()
print("locked", flush=True)
sys.stdin.read()  # hold the lock until the parent closes our stdin (or kills us)
"""


def hold_in_child(directory: Path) -> subprocess.Popen:
    """A child process that takes the lock; returns once it holds it (it says so on a pipe)."""
    child = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(directory)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = child.stdout.readline()  # blocks until the child holds the lock (or dies)
    if line.strip() != "locked":
        child.kill()
        pytest.fail(f"the child did not take the lock: {child.stderr.read()[-2000:]}")
    return child


def owner_pid(directory: Path) -> int:
    return int(json.loads((directory / ".lock").read_text())["pid"])


def test_a_live_owner_refuses_a_second_and_kill_9_frees_its_lock(tmp_path):
    child = hold_in_child(tmp_path)
    try:
        with pytest.raises(RunLocked, match=f"another process \\(pid {child.pid} on "):
            RunLock(tmp_path, wait_s=0).acquire()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=CEILING_S)
        assert child.returncode == -signal.SIGKILL
        # The dead owner's file is still there, naming it: only the kernel knows it is stale.
        assert owner_pid(tmp_path) == child.pid
        with RunLock(tmp_path):
            assert owner_pid(tmp_path) == os.getpid()
            with pytest.raises(RunLocked, match=f"pid {os.getpid()} on "):
                RunLock(tmp_path, wait_s=0).acquire()  # and this process now owns it for everyone
        assert not (tmp_path / ".lock").exists()  # released: the owner removed its file
    finally:
        child.kill()
        child.wait(timeout=CEILING_S)


def test_a_lock_held_here_refuses_another_process(tmp_path):
    probe = (
        "import sys\nfrom pathlib import Path\n"
        "from mu2e_ablate.experiment.locks import RunLock, RunLocked\n"
        "try:\n    RunLock(Path(sys.argv[1]), wait_s=0).acquire()\nexcept RunLocked as err:\n"
        "    print('refused:', err)\nelse:\n    print('acquired')\n"
    )
    with RunLock(tmp_path):
        out = subprocess.run(
            [sys.executable, "-c", probe, str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=CEILING_S,
        )
        assert out.stdout.startswith("refused:") and f"pid {os.getpid()}" in out.stdout, out
    out = subprocess.run(
        [sys.executable, "-c", probe, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=CEILING_S,
    )
    assert out.stdout.strip() == "acquired", out  # released here: the next process gets it


def _race(directory: str, barrier, results, release) -> None:
    """Take the lock when the barrier falls; the winner holds it until ``release`` is set."""
    barrier.wait(timeout=CEILING_S)
    try:
        lock = RunLock(Path(directory), wait_s=0)
        lock.acquire()
    except RunLocked:
        results.put(("refused", os.getpid()))
        return
    try:
        results.put(("held", os.getpid(), owner_pid(Path(directory))))
    except Exception as err:  # an unreadable owner file: say so rather than hang the parent
        results.put(("error", os.getpid(), repr(err)))
    release.wait(timeout=CEILING_S)
    lock.release()


@pytest.mark.parametrize("trial", range(3))
def test_six_processes_racing_on_a_dead_owners_lock_make_exactly_one_owner(tmp_path, trial):
    # A dead owner's file: the pid of a process that has exited, and no flock on it.
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    (tmp_path / ".lock").write_text(
        json.dumps({"host": "here", "pid": int(dead.stdout), "started": 0})
    )
    ctx = mp.get_context("spawn")
    barrier, results, release = ctx.Barrier(6), ctx.Queue(), ctx.Event()
    procs = [
        ctx.Process(target=_race, args=(str(tmp_path), barrier, results, release)) for _ in range(6)
    ]
    for p in procs:
        p.start()
    try:
        # The winner holds the lock until all six have answered, so every loser tried while
        # it was held: exactly one "held", five "refused", with no timing assumption.
        outcomes = [results.get(timeout=CEILING_S) for _ in procs]
    finally:
        release.set()
        for p in procs:
            p.join(timeout=CEILING_S)
    held = [o for o in outcomes if o[0] == "held"]
    assert len(held) == 1 and sum(o[0] == "refused" for o in outcomes) == 5, outcomes
    assert held[0][2] == held[0][1]  # the lock file names the winner, not the dead owner
    assert all(p.exitcode == 0 for p in procs)
    assert not (tmp_path / ".lock").exists()


def test_a_lock_taken_on_a_file_its_owner_just_removed_is_taken_again_on_the_new_one(
    tmp_path, monkeypatch
):
    # The owner releases (removes the file, then unlocks) between the second process's open()
    # and its flock(): that flock succeeds, on a file no one else will ever open again.
    first, second = RunLock(tmp_path), RunLock(tmp_path)
    first.acquire()
    real_flock = fcntl.flock
    calls = []

    def flock_after_release(fd, operation):
        calls.append(fd)
        if len(calls) == 1:
            first.release()
        return real_flock(fd, operation)

    monkeypatch.setattr(fcntl, "flock", flock_after_release)
    second.acquire()
    monkeypatch.setattr(fcntl, "flock", real_flock)
    try:
        assert len(calls) == 2  # it saw the file was gone and locked the new one
        assert second._fd is not None
        assert os.fstat(second._fd).st_ino == os.stat(tmp_path / ".lock").st_ino
        with pytest.raises(RunLocked):  # so a third process is refused: one owner
            RunLock(tmp_path, wait_s=0).acquire()
    finally:
        second.release()


# -- a second process waits for a live owner -------------------------------------------------

WAITER = """
import os, sys
from pathlib import Path
from mu2e_ablate.experiment.locks import RunLock
with RunLock(Path(sys.argv[1]), wait_s=float(sys.argv[2])):
    print("acquired", os.getpid(), flush=True)
"""


def _stderr_until(child: subprocess.Popen, needle: str) -> list[str]:
    """``child``'s stderr lines up to the first holding ``needle`` (every line if it exits first)."""
    lines = []
    for line in child.stderr:
        lines.append(line)
        if needle in line:
            break
    return lines


def test_a_second_process_waits_for_a_live_owner_with_a_line_and_takes_the_lock_after_it(
    tmp_path,
):
    holder = hold_in_child(tmp_path)
    waiter = subprocess.Popen(
        [sys.executable, "-c", WAITER, str(tmp_path), str(CEILING_S)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Its first line says whom it waits for; then a progress line (no TTY: a plain line)
        # after its first try, naming the owner. Both come while the holder holds the lock.
        said = _stderr_until(waiter, "waited for its lock [s]: ")
        text = "".join(said)
        assert (
            f"run {tmp_path.name} is being trained by another process (pid {holder.pid} on" in text
        )
        assert f"waiting for it (at most {CEILING_S} s, {LOCK_WAIT_ENV})" in text
        assert f"held_by=pid {holder.pid} on " in said[-1], text
        assert waiter.poll() is None  # still waiting: the holder has not let go
        holder.stdin.close()  # the holder releases (it removes its file) and exits
        out, err = waiter.communicate(timeout=CEILING_S)
        assert waiter.returncode == 0, err
        assert out.split() == ["acquired", str(waiter.pid)]
        assert err.splitlines()[-1].startswith(f"run {tmp_path.name}: took its lock after waiting")
        assert not (tmp_path / ".lock").exists()  # and released it in turn
    finally:
        for child in (holder, waiter):
            child.kill()
            child.wait(timeout=CEILING_S)


def test_a_wait_that_runs_out_refuses_and_zero_refuses_at_once(tmp_path, monkeypatch, capsys):
    holder = hold_in_child(tmp_path)
    try:
        monkeypatch.setenv(LOCK_WAIT_ENV, "0.6")  # the default wait_s=None reads it
        with pytest.raises(RunLocked, match=f"pid {holder.pid} on .*: refused after waiting"):
            RunLock(tmp_path).acquire()
        assert "waiting for it (at most 1 s" in capsys.readouterr().err
        monkeypatch.setenv(LOCK_WAIT_ENV, "0")
        with pytest.raises(RunLocked, match=f"pid {holder.pid} on .*: refused \\({LOCK_WAIT_ENV}"):
            RunLock(tmp_path).acquire()
        assert "waiting" not in capsys.readouterr().err  # refused without a wait
        assert owner_pid(tmp_path) == holder.pid  # the holder's lock is untouched
    finally:
        holder.kill()
        holder.wait(timeout=CEILING_S)


@pytest.mark.parametrize("value", ["soon", "-1", "nan", "inf", "1e999"])
def test_a_bad_lock_wait_is_one_line_naming_the_variable(tmp_path, monkeypatch, value):
    monkeypatch.setenv(LOCK_WAIT_ENV, value)
    with pytest.raises(LockWaitInvalid) as caught:
        RunLock(tmp_path / "run").acquire()
    message = str(caught.value)
    assert message.startswith(f"{LOCK_WAIT_ENV}={value} is invalid: accepted a number of seconds")
    assert "\n" not in message
    # bad input (a ConfigError), reported by a run's job as it reports a held lock
    assert isinstance(caught.value, ConfigError) and isinstance(caught.value, RunLocked)
    assert not (tmp_path / "run").exists()  # checked before anything is made
