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
]


@pytest.mark.parametrize("args, key", BAD)
def test_bad_override_is_one_line_exit_2_and_writes_nothing(tmp_path, args, key):
    out = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "mu2e_ablate", *args, f"results_dir={out}"],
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
