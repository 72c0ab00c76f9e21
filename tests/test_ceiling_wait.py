"""Runs started at once into one results dir that share a ceiling: every one finishes, and
the ceiling is trained once. The first to take the ceiling's run lock trains it; the others
wait for the lock (``experiment.locks``, a line saying so) and then read its done record.

Every wait is on a condition (a line on a pipe, a process's exit) with a generous ceiling
(``budgets.HUNG_S``: only a hung child reaches it), never a sleep a loaded machine could
outlast."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

from budgets import HUNG_S, TINY, cli, tiny_run

from mu2e_ablate.controllers.gains import tuned_pidr
from mu2e_ablate.experiment.ceilings import ceiling_config
from mu2e_ablate.experiment.locks import LOCK_WAIT_ENV, RunLock
from mu2e_ablate.experiment.records import run_dir, run_id

ROWS = ("headline", "sum", "ema01", "ema09")
"""PPO on the neuralized PID (P, I, D, Act) with four rewards: one ceiling per seed, since
BPTT reads no reward (``records.identity_payload``)."""
BUDGET = [*(o for o in TINY if not o.startswith("train.bptt_steps=")), "train.bptt_steps=1"]
"""TINY with a ceiling of one BPTT step."""
TRAINS_CEILING = "bptt seed 0 from pid"
"""The start of the ceiling's training progress lines (``agents.bptt``, ``train.progress_bar``)."""


class Child:
    """``python -m mu2e_ablate ARGS`` started now; its stderr read line by line on a thread
    (``waiting`` is set at the line saying it waits for a lock, or at its exit)."""

    def __init__(self, args: list[str], stdout: Path) -> None:
        self.stdout = stdout.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mu2e_ablate", *args],
            stdout=self.stdout,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONWARNINGS": "ignore"},
        )
        self.lines: list[str] = []
        self.waiting = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            if "waiting for it (at most" in line:
                self.waiting.set()
        self.waiting.set()  # it exited without waiting: the test says so

    def finish(self) -> str:
        """Wait for the exit; every line of its stderr."""
        self.proc.wait(timeout=HUNG_S)
        self._reader.join(timeout=HUNG_S)
        self.stdout.close()
        return "".join(self.lines)


def test_four_runs_started_at_once_that_share_a_ceiling_all_finish_and_train_it_once(
    tmp_path, pid_results
):
    results = tmp_path / "results"
    runs = [tiny_run(results, pid_results, f"experiment={row}", "seed=0", *BUDGET) for row in ROWS]
    assert len({run_id(ceiling_config(r)) for r in runs}) == 1  # the four share one ceiling
    ceiling = run_dir(ceiling_config(runs[0]))
    tuned_pidr(runs[0], show_progress=False)  # the PID+R tuned once here, not in each child
    # The ceiling's lock is held here while the four start, so all four meet at it whatever
    # the machine's load (none finds the ceiling done before it asks); let go once each says
    # it waits, one of them trains it and the other three wait for that one.
    lock = RunLock(ceiling, wait_s=0)
    lock.acquire()
    try:
        children = [
            Child(
                [
                    f"experiment={row}",
                    "seed=0",
                    f"results_dir={results}",
                    *BUDGET,
                    "train.progress_bar=true",  # the ceiling's training says it trains
                ],
                tmp_path / f"{row}.out",
            )
            for row in ROWS
        ]
        for child in children:
            child.waiting.wait(timeout=HUNG_S)
    finally:
        lock.release()
    errs = [child.finish() for child in children]
    codes = [child.proc.returncode for child in children]
    assert codes == [0] * len(ROWS), "\n".join(e[-1500:] for e in errs)
    for err in errs:  # each waited for the ceiling, and none gave up
        assert f"run {ceiling.name} is being trained by another process" in err, err[-1500:]
    trainers = [c.proc.pid for c, err in zip(children, errs) if TRAINS_CEILING in err]
    assert len(trainers) == 1, [e[-1500:] for e in errs]  # trained once, by one of the four
    record = json.loads((ceiling / "record.json").read_text())
    assert record["status"] == "done" and record["provenance"]["pid"] == trainers[0]
    for run in runs:
        done = json.loads((run_dir(run) / "record.json").read_text())
        assert done["status"] == "done" and done["ceiling_run_id"] == ceiling.name
        assert done["sdf_ceiling"] == record["sdf_agent"]

    # A lock wait that is no number: one line naming the variable, exit 2, no run begun.
    bad = cli(
        "experiment=headline",
        "seed=1",
        f"results_dir={results}",
        *BUDGET,
        env={LOCK_WAIT_ENV: "soon"},
    )
    assert bad.returncode == 2, bad.stderr[-1500:]
    assert bad.stderr.strip().splitlines() == [
        f"mu2e-ablate: error: {LOCK_WAIT_ENV}=soon is invalid: accepted a number of seconds >= 0 "
        f"(0: refuse a run another process holds at once), or {LOCK_WAIT_ENV} unset (21600 s)"
    ]
    seed1 = tiny_run(results, pid_results, "experiment=headline", "seed=1", *BUDGET)
    assert not run_dir(ceiling_config(seed1)).exists() and not run_dir(seed1).exists()
