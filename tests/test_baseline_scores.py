"""The baselines' held-out scores of a run (``experiment.run.baseline_scores``), memoised in
the process: the same floats as simulating them afresh, and never served to a run whose
simulator, spills or baselines differ."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from budgets import tiny_run

from mu2e_ablate.controllers.gains import tuned_gains, tuned_pidr
from mu2e_ablate.controllers.linear import LinearController
from mu2e_ablate.controllers.pid import PidController
from mu2e_ablate.experiment import run as run_module
from mu2e_ablate.experiment.run import baseline_scores, evaluation_sim
from mu2e_ablate.task.closed_loop import unregulated
from mu2e_ablate.task.evaluate import heldout_sdfs, simulate


def _fresh(cfg, sim, gains, pidr) -> dict[str, float]:
    """The scores simulated without the memo, as a run computed them before it."""
    sdfs = heldout_sdfs(
        sim,
        [cfg.seed],
        cfg.eval.episodes,
        {"pid": PidController(gains), "pidr": pidr, "noise": unregulated},
    )
    scores = {k: float(v.mean()) for k, v in sdfs.items()}
    curve = run_module.curve_episodes(cfg)
    scores["curve_pid"] = float(
        simulate(cfg.sim, curve, PidController(gains)).sdf(cfg.sim.fill_bins).mean()
    )
    return scores


@pytest.fixture
def baseline(tmp_path, pid_results):
    cfg = tiny_run(tmp_path, pid_results, "experiment=headline", "seed=0")
    return cfg, tuned_gains(cfg, show_progress=False), tuned_pidr(cfg, show_progress=False)


def test_a_memoised_score_is_the_simulated_one(baseline, monkeypatch):
    cfg, gains, pidr = baseline
    monkeypatch.setattr(run_module, "_baselines", {})
    sim = evaluation_sim(cfg)
    first = baseline_scores(cfg, sim, gains, pidr)
    assert len(run_module._baselines) == 1
    assert baseline_scores(cfg, sim, gains, pidr) == first == _fresh(cfg, sim, gains, pidr)


def _variants(cfg, gains, pidr):
    """Each input of the scores changed alone: (what, cfg, sim, gains, pidr)."""
    sim = evaluation_sim(cfg)
    noisier = replace(cfg.sim, noise_tune_rms=2 * cfg.sim.noise_tune_rms)
    bolder = LinearController(pidr.weights * 1.5, pidr.bias, pidr.feature_names, pidr.resonators)
    offset = LinearController(
        pidr.weights,
        pidr.bias + torch.tensor(0.01, dtype=pidr.bias.dtype),
        pidr.feature_names,
        pidr.resonators,
    )
    reordered = LinearController(
        pidr.weights, pidr.bias, list(reversed(pidr.feature_names)), pidr.resonators
    )
    assert pidr.resonators is not None  # the PID+R's bank: its lines' resonators
    sharper = LinearController(
        pidr.weights,
        pidr.bias,
        pidr.feature_names,
        replace(pidr.resonators, pole=0.5 * (1.0 + pidr.resonators.pole)),
    )
    return [
        ("PID+R features", cfg, sim, gains, reordered),
        ("PID+R bank", cfg, sim, gains, sharper),
        ("seed", replace(cfg, seed=3), sim, gains, pidr),
        ("held-out episodes", replace(cfg, eval=replace(cfg.eval, episodes=2)), sim, gains, pidr),
        (
            "curve episodes",
            replace(cfg, train=replace(cfg.train, curve_episodes=1)),
            sim,
            gains,
            pidr,
        ),
        (
            "evaluation simulator",
            cfg,
            replace(sim, noise_tune_rms=noisier.noise_tune_rms),
            gains,
            pidr,
        ),
        ("run's simulator", replace(cfg, sim=noisier), sim, gains, pidr),
        ("PID gains", cfg, sim, replace(gains, kp=1.3 * gains.kp), pidr),
        ("PID+R weights", cfg, sim, gains, bolder),
        ("PID+R bias", cfg, sim, gains, offset),
    ]


def test_no_input_of_the_scores_is_left_out_of_the_memo(baseline, monkeypatch):
    cfg, gains, pidr = baseline
    monkeypatch.setattr(run_module, "_baselines", {})
    baseline_scores(cfg, evaluation_sim(cfg), gains, pidr)  # memoised: the next must not hit it
    for what, c, sim, g, p in _variants(cfg, gains, pidr):
        assert baseline_scores(c, sim, g, p) == _fresh(c, sim, g, p), what
