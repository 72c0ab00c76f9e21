"""Tiny training budgets shared by the tests that train agents (seconds per run), and the
helpers that run them: the command line in a subprocess, a tiny run on tuned PID gains.

``TINY`` holds only keys every algorithm reads (a sweep applies it to PPO, SAC and BPTT
rows alike, and each option's schema refuses keys it does not read); BPTT's budget,
``train.bptt_*``, is among them, so the bptt rows and every RL run's ceiling are tiny too.
``TINY_SAC`` adds SAC's own.
"""

import functools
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
SERIAL = "hydra.launcher.n_jobs=1"
"""A multirun's jobs one after the other in the sweep's own process (Hydra's joblib launcher
with one job runs them in place): a test beside ``make test``'s other worker has no core to
spare, and a pool of two would import torch, SB3 and the kernels again in each process. The
tests of the pool itself (SIGTERM to its workers, the Ray and SLURM launchers) leave it out."""
TRAINED_ROWS = ["-m", "experiment=headline,resonator", "seed=0,1"]
"""The request of the ``trained_rows`` fixture (conftest.py): two actors (the neuralized PID,
the resonator actor) on two seeds, tiny budgets; with their ceilings, 8 done records."""
TINY_PPO = [*TINY, "algo.batch_size=430", "algo.n_epochs=2"]
TINY_SAC = [
    *TINY,
    "algo.batch_size=430",
    "algo.learning_starts=860",
    "algo.buffer_size=10000",
    "algo.gradient_steps=1",
]


HUNG_S = 4 * 3600
"""The ceiling of a wait on ``cli``'s process: no deadline on its work, which a loaded machine
may stretch many times over (the robustness test's setup ran out of a 900 s limit beside
other work), only a stop for a child that hangs."""


def cli(
    *args: str, env: dict[str, str] | None = None, **kwargs: Any
) -> subprocess.CompletedProcess:
    """``python -m mu2e_ablate ARGS`` in a subprocess, output captured, waited on until it
    exits (``HUNG_S``: only a hung child reaches that ceiling)."""
    return subprocess.run(
        [sys.executable, "-m", "mu2e_ablate", *args],
        capture_output=True,
        text=True,
        timeout=HUNG_S,
        env={**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})},
        **kwargs,
    )


def tiny_run(tmp_path: Path, pid_results: Path, *overrides: str):
    """A tiny run's config in ``tmp_path``, with the PID gains of ``pid_results`` copied in."""
    from mu2e_ablate.config.compose import compose_run

    shutil.copytree(pid_results / "pid", tmp_path / "pid", dirs_exist_ok=True)
    return compose_run([f"results_dir={tmp_path}", *TINY, *overrides])[1]


@functools.cache
def _default_config() -> str:
    """The default run's config as a record keeps it (JSON text: each record its own copy)."""
    import json
    from dataclasses import asdict

    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.util.redact import redact_tree

    return json.dumps(redact_tree(asdict(compose_run([])[1])))


def run_keys() -> dict[str, Any]:
    """What a made-up done record holds of its run beside its numbers, as a reader takes it
    (``records.DONE_KEYS``): the default run's config, PID gains, its evaluation spills."""
    import json

    return {
        "config": json.loads(_default_config()),
        "eval_episodes": 4,
        "pid_gains": {"kp": 0.1, "ki": 0.01, "kd": 0.0},
        "curve_pid_sdf": 0.8,
    }


def fake_record(results: Path, rid: str, seed: int, vs_pid: float = 1.0) -> None:
    """A done record of the current code at ``rid`` (with a model file, as done runs have),
    with every key a reader takes from one (``run_keys``)."""
    import json

    from mu2e_ablate.experiment.records import RECORD_SCHEMA_VERSION
    from mu2e_ablate.util.provenance import code_fingerprint

    record = {
        "run_id": rid,
        "schema_version": RECORD_SCHEMA_VERSION,
        "code_fingerprint": code_fingerprint(),
        "status": "done",
        "seed": seed,
        **{k: "x" for k in ("policy", "reward", "algo", "state")},
        "alpha": None,
        "features": ["P"],
        "group_id": "g",
        **{k: 0.8 for k in ("sdf_agent", "sdf_pid", "sdf_pidr", "sdf_noise", "sdf_ceiling")},
        "vs_pid": vs_pid,
        **{k: 0.0 for k in ("vs_noise", "vs_pidr", "vs_ceiling", "headroom")},
        "headroom_captured": None,
        **run_keys(),
        "timesteps": 1,
        "train_seconds": 1.0,
        "versions": {"git_commit": "c0ffee"},
        "created": "2026-12-17T00:00:00+00:00",
    }
    directory = results / "runs" / rid
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "record.json").write_text(json.dumps(record))
    (directory / "model.zip").write_bytes(b"")


def compile_latex(body: str, directory: Path) -> subprocess.CompletedProcess:
    """``body`` (a table) in a booktabs/amsmath article, through pdflatex in ``directory``
    (``table.tex`` -> ``table.pdf``). CI (``MU2E_REQUIRE_ENGINES=1``) fails without
    pdflatex, elsewhere the test skips."""
    import pytest

    pdflatex = shutil.which("pdflatex")
    if pdflatex is None:
        if os.environ.get("MU2E_REQUIRE_ENGINES") == "1":
            pytest.fail("pdflatex is required in CI (.ci/run installs texlive-latex-base)")
        pytest.skip("pdflatex is not installed (.ci/run installs texlive-latex-base)")
    document = (
        "\\documentclass{article}\n\\usepackage{booktabs}\n\\usepackage{amsmath}\n"
        "\\begin{document}\n" + body + "\\end{document}\n"
    )
    (directory / "table.tex").write_text(document)
    return subprocess.run(
        [pdflatex, "-interaction=nonstopmode", "-halt-on-error", "table.tex"],
        cwd=directory,
        capture_output=True,
        text=True,
        timeout=HUNG_S,  # a hang's ceiling, not a deadline on pdflatex's work
    )
