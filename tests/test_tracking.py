"""The macro-particle tracking backend agrees with the reduced model it validates."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import mu2e_ablate  # noqa: F401
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.sim.tracking import fit_triangle_factor, one_turn
from mu2e_ablate.task.closed_loop import unregulated
from mu2e_ablate.task.evaluate import simulate


def test_small_amplitudes_rotate_by_the_tune():
    """Far inside the triangle the map is a rotation by 2 pi (1/3 + delta): period 3."""
    x, p = np.array([1e-4]), np.array([0.0])
    for _ in range(3):
        x, p = one_turn(x, p, 0.0, 0.042)
    assert np.allclose([x[0], p[0]], [1e-4, 0.0], atol=1e-8)


def test_tracked_spill_correlates_with_the_reduced_model():
    cfg = load_sim_config("mu2e")
    episode = [Episode(0, Purpose.FIGURE, 1)]
    tracked = simulate(
        replace(cfg, backend="tracking", tracking_particles=20000), episode, unregulated
    )
    reduced = simulate(cfg, episode, unregulated)
    a = reduced.delivered[0, cfg.fill_bins :].double().numpy()
    b = tracked.delivered[0, cfg.fill_bins :].double().numpy()
    assert np.corrcoef(a, b)[0, 1] > 0.85
    assert abs(float(reduced.sdf(cfg.fill_bins)[0]) - float(tracked.sdf(cfg.fill_bins)[0])) < 0.05


def test_fitted_triangle_factor_is_near_the_preset():
    cfg = load_sim_config("mu2e")
    fit = fit_triangle_factor(cfg, deltas=np.array([2e-3, 4e-3]))
    assert abs(fit["triangle_factor"] - cfg.triangle_factor) / cfg.triangle_factor < 0.1


def test_env_runs_on_the_tracking_backend():
    env = gym.make(
        "Mu2eSpill-v0",
        setting_seed=1,
        sim_overrides={"backend": "tracking", "tracking_particles": 3000},
    )
    env.reset(seed=0)
    rates = [env.step(np.zeros(1, dtype=np.float32))[4]["spill_rate"] for _ in range(60)]
    assert 0.3 < np.mean(rates[10:]) < 2.0


@pytest.mark.slow
def test_validate_command_writes_the_comparison(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mu2e_ablate",
            "validate",
            f"results_dir={tmp_path}",
            "validate.particles=20000",
            "validate.episodes=1",
            "pid.tune_iterations=10",
            "pid.tune_episodes=2",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    result = json.loads((tmp_path / "validation" / "tracking.json").read_text())
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (
        result["correlation"] >= 0.85
        and abs(result["sdf_reduced"] - result["sdf_tracking"]) <= 0.05
    )
    assert result["closed_loop"]["sdf_tracking_pid"] > result["closed_loop"]["sdf_tracking_noise"]
    assert (tmp_path / "validation" / "tracking.png").is_file()


def test_a_run_can_be_scored_on_tracked_spills(tmp_path, pid_results):
    import shutil

    from budgets import TINY

    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.experiment.run import execute

    _, run = compose_run(
        [
            f"results_dir={tmp_path}",
            "experiment=headline",
            *TINY,
            "eval.backend=tracking",
            "eval.episodes=1",
            "sim.tracking_particles=5000",
        ]
    )
    shutil.copytree(pid_results / "pid", tmp_path / "pid")  # the tuned PID gains: it trains
    record = execute(run)
    assert record["status"] == "done" and record["eval_backend"] == "tracking"
    assert 0 < record["sdf_noise"] < record["sdf_pid"] <= 1


def _track_numpy(x, p, tunes, strength, septum):
    """The tracking loop as it was written in numpy: ``one_turn``, then the extracted removed."""
    counts = np.zeros(len(tunes), dtype=np.int64)
    for turn, delta in enumerate(tunes):
        x, p = one_turn(x, p, float(delta), strength)
        out = np.flatnonzero(x > septum)
        if out.size:
            counts[turn] = out.size
            keep = np.ones(x.size, dtype=bool)
            keep[out] = False
            x, p = x[keep], p[keep]
    return x, p, counts


def test_the_compiled_tracking_loop_is_the_numpy_one_to_the_last_bit():
    from mu2e_ablate.sim.tracking import track

    rng = np.random.default_rng(5)
    x, p = rng.standard_normal(3000), rng.standard_normal(3000)
    tunes = 2.5e-3 - 1e-3 * np.linspace(0.0, 1.0, 4000) + 1e-5 * rng.standard_normal(4000)
    got = track(x, p, tunes, 0.042, 8.0)
    want = _track_numpy(x, p, tunes, 0.042, 8.0)
    assert want[2].sum() > 100  # particles were extracted, on many turns
    for a, b in zip(got, want):
        assert a.dtype == b.dtype and np.array_equal(a, b)
