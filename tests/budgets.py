"""Tiny training budgets shared by the tests that train agents (seconds per run), and the
helpers that run them: the command line in a subprocess, a tiny run on tuned PID gains.

``TINY`` holds only keys every algorithm reads (a sweep applies it to PPO, SAC and BPTT
rows alike, and each option's schema refuses keys it does not read); BPTT's budget,
``train.bptt_*``, is among them, so the bptt rows and every RL run's ceiling are tiny too.
``TINY_SAC`` adds SAC's own.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

TINY = [
    "train.timesteps=3440",
    "train.spills=8",
    "train.curve_every=1720",
    "train.curve_episodes=2",
    "train.progress_bar=false",
    "eval.episodes=4",
    "pid.tune_iterations=3",
    "pid.tune_episodes=1",
    "pid.pidr_iterations=3",
    "train.bptt_steps=2",
    "train.bptt_spills=4",
]
TINY_PPO = [*TINY, "algo.batch_size=430", "algo.n_epochs=2"]
TINY_SAC = [
    *TINY,
    "algo.batch_size=430",
    "algo.learning_starts=860",
    "algo.buffer_size=10000",
    "algo.gradient_steps=1",
]


def cli(
    *args: str, env: dict[str, str] | None = None, **kwargs: Any
) -> subprocess.CompletedProcess:
    """``python -m mu2e_ablate ARGS`` in a subprocess, output captured (a generous ceiling:
    the machine may be loaded)."""
    return subprocess.run(
        [sys.executable, "-m", "mu2e_ablate", *args],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})},
        **kwargs,
    )


def tiny_run(tmp_path: Path, pid_results: Path, *overrides: str):
    """A tiny run's config in ``tmp_path``, with the PID gains of ``pid_results`` copied in."""
    from mu2e_ablate.config.compose import compose_run

    shutil.copytree(pid_results / "pid", tmp_path / "pid", dirs_exist_ok=True)
    return compose_run([f"results_dir={tmp_path}", *TINY, *overrides])[1]
