"""The one definition of features, rewards and metrics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mu2e_ablate.config.schema import EmaReward, SumReward
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.metrics import band_variance_shares, sdf, vs_noise, vs_pid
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
