"""Engines beyond the defaults, on this machine: Hydra's Ray launcher on a local Ray
cluster, the submitit launcher on a single-node SLURM cluster, Optuna on a PostgreSQL server."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from budgets import TINY, TRAINED_ROWS
from engines import _missing


def _records(results: Path) -> dict[str, dict]:
    out = {}
    for path in results.glob("runs/*/record.json"):
        record = json.loads(path.read_text())
        out[record["run_id"]] = record
    return out


RAY_ROWS = [*TRAINED_ROWS[:2], "seed=0"]
"""``trained_rows``' two rows on seed 0: two jobs per launch (the ceilings', then the rows'),
one per CPU of the Ray cluster."""


def _tuned_pid(trained_rows: Path, results: Path) -> None:
    """``results`` given ``trained_rows``' PID gains and PID+R weights (``pid/``, keyed by what
    their tuning reads: the same budget): the launcher's jobs train, nothing is tuned again."""
    shutil.copytree(trained_rows / "pid", results / "pid")


def _sweep(results: Path, *extra: str) -> subprocess.CompletedProcess:
    args = [
        sys.executable,
        "-m",
        "mu2e_ablate",
        *RAY_ROWS,
        f"results_dir={results}",
        *TINY,
        *extra,
    ]
    # Ray runs its workers at niceness 15 by default: on a busy machine they would get a
    # sliver of the CPU beside other jobs; 0 gives them the share any process gets.
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "RAY_worker_niceness": "0"}
    return subprocess.run(args, capture_output=True, text=True, timeout=1500, env=env)


@pytest.mark.slow
def test_ray_launcher_gives_the_joblib_launchers_results(request, tmp_path):
    """Seed 0 of the sweep of ``trained_rows`` (joblib's launcher, its jobs in one process),
    on Ray: the same records."""
    if importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None:
        _missing("hydra-ray-launcher (the [ray] extra)")
    trained_rows = request.getfixturevalue("trained_rows")  # trained only when Ray is here
    _tuned_pid(trained_rows, tmp_path / "ray")
    # A local Ray cluster of 2 CPUs, started by the launcher itself (no dashboard: faster).
    ray = _sweep(
        tmp_path / "ray",
        "hydra/launcher=ray",
        "+hydra.launcher.ray.init.num_cpus=2",
        "+hydra.launcher.ray.init.include_dashboard=false",
    )
    assert ray.returncode == 0, ray.stderr[-3000:]
    a = {i: r for i, r in _records(trained_rows).items() if r["seed"] == 0}
    b = _records(tmp_path / "ray")
    assert set(a) == set(b) and len(a) == 2 + 2  # 2 rows x seed 0 + their 2 ceilings
    for run_id, record in a.items():
        for key in ("sdf_agent", "sdf_pid", "sdf_pidr", "sdf_ceiling"):
            assert b[run_id][key] == record[key], (run_id, key)


@pytest.mark.slow
def test_submitit_slurm_launcher_on_a_single_node_cluster(request, tmp_path):
    from engines import slurm_cluster

    with slurm_cluster() as env:
        _tuned_pid(request.getfixturevalue("trained_rows"), tmp_path)  # only when SLURM is here
        args = [
            sys.executable,
            "-m",
            "mu2e_ablate",
            "-m",
            "experiment=headline",
            "seed=0,1",
            "hydra/launcher=submitit_slurm",
            "hydra.launcher.partition=test",
            "hydra.launcher.cpus_per_task=1",
            "hydra.launcher.timeout_min=30",
            f"results_dir={tmp_path}",
            *TINY,
        ]
        proc = subprocess.run(
            args,
            capture_output=True,
            text=True,
            timeout=1500,
            env={**os.environ, **env, "PYTHONWARNINGS": "ignore"},
        )
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = _records(tmp_path)
    assert sorted(r["config"]["row"] for r in records.values()) == [
        "ceiling",
        "ceiling",
        "headline",
        "headline",
    ]
    assert all(r["status"] == "done" for r in records.values())


@pytest.mark.slow
def test_a_plain_postgresql_url_opens_a_study_on_a_real_server(tmp_path, pid_results):
    """README's ``tune.storage=postgresql://user@host/db`` (no ``+driver``): SQLAlchemy then
    picks its default driver, psycopg 3, which the package depends on; the study opens and
    ``mu2e-ablate optuna`` adds a trial to it."""
    import optuna
    import sqlalchemy
    from budgets import TINY
    from engines import postgres_server

    # the gradient-tuned PID the study starts from, tuned already: the command adds a trial
    shutil.copytree(pid_results / "pid", tmp_path / "pid")
    with postgres_server() as url:
        plain = url.replace("+psycopg2", "")
        assert plain.startswith("postgresql://")
        assert sqlalchemy.make_url(plain).get_dialect().driver == "psycopg"
        optuna.create_study(study_name="plain-url", storage=plain).optimize(
            lambda trial: trial.suggest_float("x", 0, 1), n_trials=1
        )
        assert len(optuna.load_study(study_name="plain-url", storage=plain).trials) == 1
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "mu2e_ablate",
                "optuna",
                f"tune.storage={plain}",
                "tune.study_name=cli",
                "tune.n_trials=1",
                "tune.pid_episodes=1",
                f"results_dir={tmp_path}",
                *TINY,
            ],
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "PYTHONWARNINGS": "ignore"},
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        trials = optuna.load_study(study_name="cli", storage=plain).trials
        assert [t.state for t in trials] == [optuna.trial.TrialState.COMPLETE]
