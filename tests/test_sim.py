"""The reduced spill model: flat without disturbance, calibrated, batched, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import run_closed_loop, unregulated
from mu2e_ablate.task.evaluate import heldout_sdf, simulate


def test_spill_is_flat_without_ripple_and_noise():
    cfg = load_sim_config("mu2e", ripple_tune=[0.0] * 5, noise_tune_rms=0.0, monitor_noise=0.0)
    trace = simulate(cfg, [Episode(0, Purpose.EVAL, 0)], unregulated)
    rate = trace.delivered[0, cfg.fill_bins :].double().numpy()
    assert np.allclose(rate, 1.0, atol=5e-3), rate[:20]
    assert float(trace.sdf(cfg.fill_bins)[0]) > 0.999


def test_transit_conserves_the_extracted_beam():
    """Counts delivered plus counts still in transit equal the beam extracted by the triangle."""
    cfg = load_sim_config("mu2e", dtype="float64")
    model = ReducedSpillModel(cfg)
    dist = draw_disturbance(cfg, [Episode(2, Purpose.EVAL, 1)])
    state = model.initial_state(dist)
    start = float(state.extracted[0])
    delivered = 0.0
    for _ in range(cfg.n_steps):
        state, rate, _ = model.step(state, torch.zeros(1, dtype=torch.float64), dist)
        delivered += float(rate[0]) * model.nominal_bin
    in_transit = float(state.arrivals.sum())
    assert abs(delivered + in_transit - (float(state.extracted[0]) - start)) < 1e-9


def test_calibration_normal_preset():
    cfg = load_sim_config("mu2e")
    per_seed = heldout_sdf(cfg, range(9), 32, unregulated).mean(axis=1)
    assert 0.55 <= np.median(per_seed) <= 0.65, per_seed
    assert np.all((per_seed >= 0.40) & (per_seed <= 0.80)), per_seed


def test_calibration_pathological_preset():
    cfg = load_sim_config("pathological")
    per_seed = heldout_sdf(cfg, range(9), 32, unregulated).mean(axis=1)
    assert 0.45 <= np.median(per_seed) <= 0.55, per_seed


def test_each_spill_depends_only_on_its_episode(sim_cfg):
    episodes = [Episode(s, Purpose.TRAIN, i) for s, i in [(0, 0), (3, 7), (8, 2)]]
    # The draw is bitwise a function of the episode alone, whatever the batch around it.
    drawn, drawn_alone = (
        draw_disturbance(sim_cfg, episodes),
        draw_disturbance(sim_cfg, episodes[1:2]),
    )
    assert torch.equal(drawn.tune[1], drawn_alone.tune[0])
    assert torch.equal(drawn.monitor_noise[1], drawn_alone.monitor_noise[0])
    # The spill equals it to float32 rounding: torch's vectorised kernels may round a batch of
    # 3 and one of 1 differently (2.4e-7 measured on one CPU, 0 on another); another spill
    # differs by O(1).
    batch = simulate(sim_cfg, episodes, unregulated).delivered
    alone = simulate(sim_cfg, [episodes[1]], unregulated).delivered
    assert torch.allclose(batch[1], alone[0], rtol=0, atol=1e-5)
    assert (batch[0] - alone[0]).abs().max() > 0.1


def test_same_episode_same_spill_and_streams_differ(sim_cfg):
    a = draw_disturbance(sim_cfg, [Episode(1, Purpose.TRAIN, 5)])
    b = draw_disturbance(sim_cfg, [Episode(1, Purpose.TRAIN, 5)])
    c = draw_disturbance(sim_cfg, [Episode(1, Purpose.EVAL, 5)])
    assert torch.equal(a.tune, b.tune) and torch.equal(a.monitor_noise, b.monitor_noise)
    assert not torch.equal(a.tune, c.tune)


def test_float64_matches_float32(sim_cfg):
    """The float32 spill's SDF is the float64 one's to float32 rounding: 0.6e-7 to 0.9e-7 apart
    measured (seeds 0, 4, 7; 2026-12-19), so 1e-6 leaves a 10x margin for another CPU's
    rounding, and a loss of precision of 1e-5 (0.001 points of vs PID) fails."""
    cfg64 = load_sim_config("mu2e", dtype="float64")
    episodes = [Episode(4, Purpose.EVAL, i) for i in range(4)]
    sdf32 = simulate(sim_cfg, episodes, unregulated).sdf(sim_cfg.fill_bins)
    sdf64 = simulate(cfg64, episodes, unregulated).sdf(cfg64.fill_bins)
    assert sdf32.dtype == torch.float32 and sdf64.dtype == torch.float64
    assert torch.allclose(sdf32.double(), sdf64, rtol=0, atol=1e-6)
    assert float((sdf32.double() - sdf64).abs().max()) > 0  # two precisions, really


@pytest.mark.parametrize("latency", [0, 2])
def test_latency_delays_the_command(latency):
    """A step command moves the spill only after the latency."""
    cfg = load_sim_config(
        "mu2e",
        ripple_tune=[0.0] * 5,
        noise_tune_rms=0.0,
        monitor_noise=0.0,
        latency_steps=latency,
        transit_delay_ms=0.0,
        transit_tail_ms=0.01,
    )
    model = ReducedSpillModel(cfg)
    dist = draw_disturbance(cfg, [Episode(0, Purpose.EVAL, 0)])
    kick_at = 50

    def kick(state):
        return torch.full_like(state.error, 0.5 if state.step >= kick_at else 0.0)

    base = run_closed_loop(model, dist, unregulated).delivered[0]
    kicked = run_closed_loop(model, dist, kick).delivered[0]
    moved = torch.nonzero((kicked - base).abs() > 1e-3).flatten()
    assert int(moved[0]) == kick_at + latency


def test_the_noise_filter_is_scipys_lfilter_to_the_last_bit():
    """``ar1_filter`` stands in for ``scipy.signal.lfilter([1], [1, -a], x, axis=1)`` (whose
    import costs a second of every process's start): the same bits on batches of every
    shape, poles and scales, so the spills drawn are the ones the records were made on."""
    from scipy.signal import lfilter

    from mu2e_ablate.sim.disturbance import ar1_filter

    rng = np.random.default_rng(7)
    for _ in range(50):
        batch, samples = int(rng.integers(1, 70)), int(rng.integers(1, 5000))
        a = float(np.exp(-rng.uniform(1e-3, 5.0)))
        x = rng.standard_normal((batch, samples)) * rng.uniform(1e-6, 10.0)
        assert np.array_equal(ar1_filter(x, a), lfilter([1.0], [1.0, -a], x, axis=1))
