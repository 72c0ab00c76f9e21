"""Bad input: one line naming the key and what is accepted, exit 2, nothing written."""

from __future__ import annotations

import subprocess
import sys

import pytest

BAD = [
    (["foo=1"], "foo"),
    (["state=foo"], "state"),
    (["sim=nope"], "sim"),
    (["sim.latency_steps=-1"], "sim.latency_steps"),
    (["reward.alpha=1.5"], "reward.alpha"),
    (["train.spills=0"], "train.spills"),
    (["seed=abc"], "seed"),
    (["algo=ppo2"], "algo"),
    (["policy.init=bar"], "policy.init"),
    (["experiment=foo"], "experiment"),
    (["train.timesteps=0"], "train.timesteps"),
    (["train.timesteps=1e6"], "train.timesteps"),
    (["results_dir="], "results_dir"),
    (["validate", "validate.setting_seed=-1"], "validate.setting_seed"),
    (["validate", "validate.particles=100000000000000000000"], "validate.particles"),
    (["-m", "hydra/launcher=nope"], "hydra/launcher"),
    (["-m", "hydra.launcher.n_jobs=abc"], "hydra.launcher.n_jobs"),
    (["-m", "hydra.launcher.n_jobs=0"], "hydra.launcher.n_jobs"),
    (["-m", "reward.alpha=interval(0,1)"], "reward.alpha"),
    (["-m", "seed=range(0,0)"], "seed"),
    (["optuna", "tune.storage=postgresql://nobody@127.0.0.1:1/db"], "tune.storage"),
    (["foo.bar=1"], "foo.bar"),
]


@pytest.mark.parametrize("args, key", BAD)
def test_bad_override_is_one_line_exit_2_and_writes_nothing(tmp_path, args, key):
    out = tmp_path / "results"
    lead = 1 if "=" not in args[0] else 0
    proc = subprocess.run(
        # results_dir before the case's own overrides (after its command or -m), so a bad
        # results_dir= among them wins
        [sys.executable, "-m", "mu2e_ablate", *args[:lead], f"results_dir={out}", *args[lead:]],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "accepted" in lines[0], proc.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_bad_override_of_a_subcommand(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mu2e_ablate",
            "baseline",
            "reward.alpha=-0.1",
            f"results_dir={tmp_path}/r",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "reward.alpha" in proc.stderr
    assert not (tmp_path / "r").exists()


def test_unknown_subcommand(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mu2e_ablate", "tabel"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2 and "tabel" in proc.stderr and "accepted" in proc.stderr
