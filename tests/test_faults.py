"""Faults: missing models, corrupt records, full disks, interrupts, bad env input (the run
lock's own faults: tests/test_locks.py)."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from budgets import TINY

import mu2e_ablate  # noqa: F401  (registers the env)
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.experiment.records import done_record, run_dir


@pytest.fixture
def tuned(tmp_path, pid_results) -> Path:
    """``tmp_path`` with the session's tuned PID gains (``pid_results``): a run here trains."""
    import shutil

    shutil.copytree(pid_results / "pid", tmp_path / "pid")
    return tmp_path


def _tiny(tmp_path: Path, *extra: str):
    return compose_run(
        [
            f"results_dir={tmp_path}",
            "experiment=bptt_headline",
            *TINY,
            "train.bptt_steps=1",
            "train.bptt_spills=2",
            *extra,
        ]
    )[1]


def test_a_done_run_without_its_model_is_missing_and_trained_again(tuned):
    from mu2e_ablate.experiment.run import execute

    run = _tiny(tuned)
    first = execute(run)
    (run_dir(run) / "model.zip").unlink()
    assert done_record(run) is None
    again = execute(run)
    assert not again.get("skipped") and (run_dir(run) / "model.zip").is_file()
    assert again["sdf_agent"] == first["sdf_agent"]


def test_a_corrupt_record_counts_as_missing_and_the_run_replaces_it(tuned, capsys):
    from mu2e_ablate.experiment.run import execute

    run = _tiny(tuned)
    path = run_dir(run) / "record.json"
    path.parent.mkdir(parents=True)
    path.write_bytes(os.urandom(256))
    assert done_record(run) is None
    assert str(path) in capsys.readouterr().err
    record = execute(run)
    assert record["status"] == "done" and json.loads(path.read_text())["run_id"] == record["run_id"]


def test_a_full_disk_leaves_no_half_record_no_temp_and_no_lock(tuned, monkeypatch):
    from mu2e_ablate.errors import RunFailed
    from mu2e_ablate.experiment.run import execute

    run = _tiny(tuned)
    real_fsync = os.fsync
    hits = []

    def full(fd):
        """The disk fills up under the record's temp file: half of it reached the disk."""
        name = os.readlink(f"/proc/self/fd/{fd}")
        if Path(name).name.startswith(".record.json."):
            os.ftruncate(fd, os.fstat(fd).st_size // 2)
            hits.append(name)
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    # Below the real write_text_atomic: its own cleanup is what is under test.
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(RunFailed, match="No space left"):
        execute(run)
    assert len(hits) == 2  # the done record, then the failed one
    left = sorted(p.name for p in run_dir(run).iterdir())
    assert "record.json" not in left and ".lock" not in left
    assert not [n for n in left if n.endswith(".tmp") or "partial" in n or "record" in n], left
    assert "model.zip" in left  # the run got as far as its record
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert execute(run)["status"] == "done"  # the rerun finds nothing in its way


def test_a_write_error_is_one_line_exit_2(monkeypatch, capsys):
    import mu2e_ablate.cli as cli

    def boom(args):
        raise OSError(errno.ENOSPC, "No space left on device", "/full/record.json")

    monkeypatch.setattr(cli, "dispatch", boom)
    assert cli.main(["table"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/full/record.json" in err[0] and "No space left" in err[0]


def test_a_failed_figure_write_leaves_no_file(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from mu2e_ablate.report.spills import save_figure

    fig = Figure()
    fig.subplots().plot([0, 1])

    def broken(self, fname, **kwargs):
        Path(fname).write_bytes(b"half a png")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", broken)
    with pytest.raises(OSError):
        save_figure(fig, tmp_path / "forest")
    assert list(tmp_path.iterdir()) == []


def test_sigterm_stops_the_sweep_in_one_line_and_its_workers_with_it(tmp_path, pid_results):
    import shutil

    shutil.copytree(pid_results / "pid", tmp_path / "pid")  # tuned gains: the workers start
    args = [
        sys.executable,
        "-m",
        "mu2e_ablate",
        "-m",
        "experiment=headline",
        "seed=0,1,2,3",
        f"results_dir={tmp_path}",
        # long runs to interrupt, after tiny ceilings
        *[a for a in TINY if not a.startswith("train.timesteps")],
        "train.timesteps=2000000",
    ]
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    deadline = time.time() + 600
    workers: set[int] = set()
    while time.time() < deadline and proc.poll() is None and len(workers) < 2:
        workers = _descendants(proc.pid) - {proc.pid}
        time.sleep(0.5)
    assert proc.poll() is None and workers, "the sweep never started its workers"
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)  # the parent only, as a scheduler's cancel would
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130
    assert len([line for line in err.splitlines() if line.startswith("mu2e-ablate:")]) == 1
    assert "Traceback" not in err
    deadline = time.time() + 120
    while time.time() < deadline and any(_alive(pid) for pid in workers):
        time.sleep(0.5)
    assert not any(_alive(pid) for pid in workers)


def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        out.add(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo += [int(c) for c in task.read_text().split()]
            except OSError:
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("kwargs", [{"setting_seed": -1}, {"setting_seed": 1.7}, {"purpose": 9}])
def test_the_env_refuses_bad_arguments(kwargs):
    with pytest.raises(ConfigError, match="accepted"):
        gym.make("Mu2eSpill-v0", **kwargs)


@pytest.mark.parametrize("action", [None, np.zeros(3), "x"])
def test_the_env_refuses_a_bad_action(action):
    env = gym.make("Mu2eSpill-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="accepted a number or an array of shape"):
        env.step(action)
