"""The one definition of features, rewards and metrics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mu2e_ablate.config.schema import EmaReward, SumReward
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.metrics import (
    band_variance_shares,
    headroom_captured,
    sdf,
    sdf_numpy,
    vs_noise,
    vs_pid,
)
from mu2e_ablate.task.rewards import initial_reward, reward_step

RATES = [0.0, 0.5, 1.2, 0.9, 1.1, 1.0]


def run_features(rates, fill_bins=1):
    state = feat.initial_features(1, torch.float64)
    for x in rates:
        state = feat.act(state, torch.tensor([0.25], dtype=torch.float64))
        state = feat.observe(state, torch.tensor([x], dtype=torch.float64), fill_bins)
    return state


def test_features_follow_their_definitions():
    state = run_features(RATES, fill_bins=1)
    errors = [0.0] + [x - 1.0 for x in RATES[1:]]  # fill-up bin masked
    values = {n: float(feat.raw_feature(state, n)[0]) for n in feat.FEATURE_SCALES}
    assert values["P"] == pytest.approx(errors[-1])
    assert values["I"] == pytest.approx(sum(errors))
    assert values["D"] == pytest.approx(errors[-1] - errors[-2])
    assert values["Act"] == pytest.approx(0.25)
    assert values["CD"] == pytest.approx(RATES[-1] - RATES[-2])
    assert values["Over1"] == pytest.approx(3 / 5)
    vec = feat.feature_vector(state, ["I", "P"])
    assert vec.shape == (1, 2) and float(vec[0, 0]) == pytest.approx(
        sum(errors) / feat.INTEGRAL_SCALE
    )
    # the torch side refuses what the kernels refuse: a name outside the one enumeration
    with pytest.raises(KeyError, match="'Q': accepted P, I, D, Act, CD, Over1, Res"):
        feat.feature_vector(state, ["P", "Q"])


def test_ema_and_sum_rewards():
    errors = torch.tensor([[0.5], [-0.2], [0.1]], dtype=torch.float64)
    for cfg in (EmaReward(alpha=0.3), SumReward()):
        state, got = initial_reward(1, torch.float64), []
        for e in errors:
            state, r = reward_step(cfg, state, e)
            got.append(float(r[0]))
        if cfg.kind == "ema":
            ema, want = 0.0, []
            for e in errors.flatten().tolist():
                ema = 0.3 * abs(e) + 0.7 * ema
                want.append(-ema)
        else:
            want = list(-np.cumsum(np.abs(errors.flatten().numpy())))
        assert got == pytest.approx(want)


def test_sdf_is_one_over_one_plus_variance():
    rng = np.random.default_rng(0)
    x = rng.gamma(2.0, 1.0, 430)
    body = x[5:] / x[5:].mean()
    assert float(sdf(torch.tensor(x))) == pytest.approx(1.0 / (1.0 + body.var()))
    assert float(sdf(torch.ones(430))) == pytest.approx(1.0)


def test_relative_improvements():
    assert vs_pid(0.8, 0.75) == pytest.approx(100 * 0.05 / 0.75)
    assert vs_noise(0.6, 0.6) == 0.0
    # 100 (SDF_agent - SDF_noise) / SDF_noise, worked by hand: relative to the noise's SDF,
    # so swapping the two is not the negative (+50 % one way, -33.3 % the other)
    assert vs_noise(0.9, 0.6) == pytest.approx(50.0)
    assert vs_noise(0.45, 0.6) == pytest.approx(-25.0)
    assert vs_noise(0.6, 0.9) == pytest.approx(-100.0 / 3)
    assert vs_noise(0.75, 0.5) == pytest.approx(50.0)  # a ratio: the same gain at any scale


def test_band_shares_find_a_line():
    t = (np.arange(430) + 0.5) * 1e-4
    x = 1 + 0.3 * np.sin(2 * np.pi * 300 * t)
    shares = band_variance_shares(x, 0.1)
    assert shares.argmax() == 2 and shares.sum() == pytest.approx(1.0)


def test_sdf_leaves_out_the_fill_bins_and_is_per_spill():
    x = torch.tensor([[0.0, 0.1, 1.0, 3.0], [2.0, 2.0, 2.0, 2.0]], dtype=torch.float64)
    # spill 0 from bin 2: (1, 3): <x>^2 / <x^2> = 4 / 5; from bin 1: (0.1, 1, 3)
    assert sdf(x, fill_bins=2).tolist() == pytest.approx([0.8, 1.0])
    body = np.array([0.1, 1.0, 3.0])
    assert float(sdf(x, fill_bins=1)[0]) == pytest.approx(body.mean() ** 2 / (body**2).mean())
    long = torch.cat([torch.zeros(5), torch.tensor([1.0, 3.0])])  # 5 fill bins unless told
    assert float(sdf(long)) == pytest.approx(0.8)


def test_sdf_numpy_is_sdf_of_a_float64_array():
    rng = np.random.default_rng(1)
    x = rng.gamma(2.0, 1.0, (3, 40)).astype(np.float32)
    got = sdf_numpy(x.tolist(), 7)  # any array-like, in float64
    assert isinstance(got, np.ndarray) and got.dtype == np.float64 and got.shape == (3,)
    want = sdf(torch.tensor(x.astype(np.float64)), 7).numpy()
    assert np.array_equal(got, want)
    assert np.array_equal(
        sdf_numpy(x.astype(np.float64)), sdf(torch.tensor(x, dtype=torch.float64)).numpy()
    )


def test_vs_pid_and_headroom_captured_worked_by_hand():
    assert vs_pid(0.6, 0.8) == pytest.approx(-25.0)  # relative to the PID's SDF
    assert vs_pid(0.9, 0.6) == pytest.approx(50.0)
    # (agent - pid) / (ceiling - pid): 0.05 of a headroom of 0.1
    assert headroom_captured(0.85, 0.8, 0.9) == pytest.approx(0.5)
    assert headroom_captured(0.78, 0.8, 0.9) == pytest.approx(-0.2)  # below the PID
    assert headroom_captured(0.95, 0.8, 0.9) == pytest.approx(1.5)  # above the ceiling
    assert headroom_captured(0.85, 0.8, 0.8) is None  # no headroom
    assert headroom_captured(0.85, 0.8, 0.7) is None  # a ceiling below the PID


def test_band_shares_are_each_lines_power_in_its_band():
    # 1000 bins of 0.1 ms: 10 Hz resolution, every line on a frequency bin, so the power of
    # a line of amplitude A is A^2 (times a factor common to all) and none leaks
    t = np.arange(1000) * 1e-4
    amplitudes = {50.0: 0.1, 150.0: 0.2, 200.0: 0.05, 700.0: 0.3, 2000.0: 0.15}
    x = 2.0 + sum(a * np.sin(2 * np.pi * f * t) for f, a in amplitudes.items())
    bands = [[50.0], [150.0], [200.0], [700.0], [2000.0]]  # 200 Hz: [200, 500), lo included
    power = np.array([sum(amplitudes[f] ** 2 for f in band) for band in bands])
    shares = band_variance_shares(x, 0.1)
    assert shares == pytest.approx(power / power.sum(), abs=1e-9)  # the mean of 2 is no line
    assert band_variance_shares(3.0 * x, 0.1) == pytest.approx(shares, abs=1e-12)
    # other edges; a batch of spills, shape (B, bands)
    two = np.stack([x, 2.0 + 0.1 * np.sin(2 * np.pi * 2000.0 * t)])
    got = band_variance_shares(two, 0.1, edges_hz=(160.0,))
    low = (0.1**2 + 0.2**2) / power.sum()
    assert got.shape == (2, 2)
    assert got == pytest.approx(np.array([[low, 1 - low], [0.0, 1.0]]), abs=1e-9)
    # another bin width: the same samples 0.2 ms apart are lines at half the frequencies
    # (25, 75 | 100, 350 | 1000 Hz)
    halved = band_variance_shares(x, 0.2, edges_hz=(90.0, 360.0))
    want = np.array([power[0] + power[1], power[2] + power[3], power[4]]) / power.sum()
    assert halved == pytest.approx(want, abs=1e-9)


def test_metrics_of_float32_rates_are_computed_in_float64():
    rng = np.random.default_rng(2)
    x = rng.gamma(2.0, 1.0, (2, 430)).astype(np.float32)
    wide = x.astype(np.float64)
    assert np.array_equal(sdf_numpy(x), sdf(torch.tensor(wide)).numpy())
    assert sdf_numpy(x).dtype == np.float64
    shares = band_variance_shares(x, 0.1)
    assert shares.dtype == np.float64 and np.array_equal(shares, band_variance_shares(wide, 0.1))


def test_the_lowest_band_starts_at_0_hz():
    # 2 s of 0.1 ms bins: a 0.5 Hz drift is in the band below the first edge
    t = np.arange(20000) * 1e-4
    shares = band_variance_shares(1.0 + 0.2 * np.sin(2 * np.pi * 0.5 * t), 0.1)
    assert shares[0] == pytest.approx(1.0, abs=1e-9)
