"""The table's statistics against values worked out independently: by hand, by the
textbook formula in numpy, by a bootstrap done by hand (scipy only for the sign-flip test)."""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy import stats

from mu2e_ablate.report.latex import _captured
from mu2e_ablate.report.stats import curve_band, holm, iqm, mean_ci, paired_p, sign_flip_p


def test_holm_adjusts_in_order_and_keeps_nan_out():
    assert np.allclose(holm([0.01, 0.04, 0.03, math.nan])[:3], [0.03, 0.06, 0.06])
    assert math.isnan(holm([0.01, 0.04, 0.03, math.nan])[3])
    assert holm([0.5, 0.9]) == [1.0, 1.0]


def test_sign_flip_is_the_exact_paired_permutation_test():
    rng = np.random.default_rng(3)
    diff = rng.normal(0.4, 1.0, 7)
    want = stats.permutation_test(
        (diff,), np.mean, permutation_type="samples", alternative="two-sided", n_resamples=math.inf
    ).pvalue
    assert math.isclose(sign_flip_p(diff), want, rel_tol=1e-9)
    assert math.isclose(sign_flip_p(np.ones(5)), 2 / 32)


def test_sign_flip_of_a_hand_counted_case():
    # (+-1 +-2 +-3) / 3: of the 8 sign patterns only +1+2+3 and -1-2-3 reach |mean| = 2
    assert math.isclose(sign_flip_p(np.array([1.0, 2.0, 3.0])), 2 / 8)
    # +-1 +-1 +-2: |sum| = 4 (2 patterns), 2 (4 patterns), 0 (2 patterns); observed 2
    assert math.isclose(sign_flip_p(np.array([1.0, -1.0, 2.0])), 6 / 8)


def test_iqm_is_the_mean_of_the_middle_half_worked_by_hand():
    assert iqm(np.arange(1.0, 9.0)) == 4.5  # 1..8: drop 1, 2 and 7, 8; (3+4+5+6)/4
    # sorted -50, 1, 2, 3, 4, 5, 6, 100: the outliers go, (2+3+4+5)/4 stays
    assert iqm(np.array([1.0, 2.0, 3.0, 4.0, 100.0, -50.0, 5.0, 6.0])) == 3.5
    assert iqm(np.array([10.0, 1.0, 3.0, 2.0])) == 2.5  # (2+3)/2
    assert math.isnan(iqm(np.array([])))


def _t_two_sided(t: float, dof: int) -> float:
    """Two-sided p of Student's t by the density's integral (Simpson, 20,001 points)."""
    c = math.gamma((dof + 1) / 2) / (math.sqrt(dof * math.pi) * math.gamma(dof / 2))
    x = np.linspace(0.0, abs(t), 20001)
    f = c * (1 + x * x / dof) ** (-(dof + 1) / 2)
    h = x[1] - x[0]
    inner = h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())
    return 1.0 - 2.0 * inner


def test_paired_p_is_the_textbook_paired_t_test_and_pairs_by_seed():
    rng = np.random.default_rng(7)
    shared = rng.normal(0.0, 5.0, 6)  # a seed-to-seed spread both rows share
    seeds = [3, 8, 1, 0, 5, 2]
    a = {s: float(shared[i] + 0.3 + rng.normal(0, 0.2)) for i, s in enumerate(seeds)}
    b = {s: float(shared[i]) for i, s in enumerate(seeds)}
    d = np.array([a[s] - b[s] for s in seeds])
    t = d.mean() / (d.std(ddof=1) / math.sqrt(d.size))
    want = _t_two_sided(t, d.size - 1)
    assert 0 < want < 0.05  # the shared spread is paired away
    assert math.isclose(paired_p(a, b), want, rel_tol=1e-6)
    # pairing is by seed, not by position: another insertion order, and a seed only one
    # row has, change nothing
    b_reordered = {s: b[s] for s in reversed(seeds)}
    assert math.isclose(paired_p(a, b_reordered), want, rel_tol=1e-6)
    assert math.isclose(paired_p({**a, 99: 1e6}, b_reordered), want, rel_tol=1e-6)
    assert paired_p(a, a) == 1.0
    assert math.isnan(paired_p({0: 1.0}, {0: 2.0, 1: 3.0}))  # one common seed: no test


def _percentile_bootstrap(values: np.ndarray, resamples: int = 200_000) -> tuple[float, float]:
    rng = np.random.default_rng(12345)
    idx = rng.integers(0, values.size, (resamples, values.size))
    means = values[idx].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _bca_bootstrap(values: np.ndarray, resamples: int = 200_000) -> tuple[float, float]:
    """The BCa interval by its textbook formulas (Efron & Tibshirani ch. 14): the bias
    correction z0 from the share of resampled means below the mean, the acceleration from
    the jackknife, and the percentile levels they move."""
    rng = np.random.default_rng(12345)
    means = values[rng.integers(0, values.size, (resamples, values.size))].mean(axis=1)
    z0 = stats.norm.ppf(np.mean(means < values.mean()))
    jack = np.array([np.delete(values, i).mean() for i in range(values.size)])
    dev = jack.mean() - jack
    a = (dev**3).sum() / (6 * (dev**2).sum() ** 1.5)
    low, high = (
        float(np.percentile(means, 100 * stats.norm.cdf(z0 + (z0 + z) / (1 - a * (z0 + z)))))
        for z in stats.norm.ppf([0.025, 0.975])
    )
    return low, high


def test_mean_ci_of_a_skewed_sample_is_bca_not_the_percentile_interval():
    # 9 seeds skewed to the right (as vs_pid is when one seed gains much): BCa moves both
    # bounds up from the percentile interval's, the upper one by about a third of the spread
    values = np.array([0.1, 0.2, 0.3, 0.4, 0.6, 0.9, 1.5, 2.8, 6.0])
    spread = values.std()
    _, low, high = mean_ci(values)
    bca_low, bca_high = _bca_bootstrap(values)
    pct_low, pct_high = _percentile_bootstrap(values)
    assert bca_high - pct_high > 0.2 * spread  # the two intervals are told apart
    assert abs(low - bca_low) < 0.03 * spread and abs(high - bca_high) < 0.03 * spread
    assert abs(high - pct_high) > 0.2 * spread and low > pct_low + 0.05 * spread


def test_mean_ci_matches_a_bootstrap_done_by_hand_and_shrinks_with_n():
    # A symmetric sample: BCa's bias and acceleration corrections vanish, so its interval
    # is the plain percentile bootstrap's.
    values = np.array([-3.0, -2.0, -1.5, -0.5, 0.5, 1.5, 2.0, 3.0]) + 10.0
    mean, low, high = mean_ci(values)
    assert mean == 10.0
    want_low, want_high = _percentile_bootstrap(values)
    spread = values.std()
    assert abs(low - want_low) < 0.05 * spread and abs(high - want_high) < 0.05 * spread
    assert math.isclose(high - mean, mean - low, rel_tol=0.05)  # symmetric about the mean
    # The same values, each 4 times: same spread, 4x the seeds, half the width
    # (the bootstrap standard error goes as 1 / sqrt(n)).
    _, low4, high4 = mean_ci(np.repeat(values, 4))
    assert math.isclose((high4 - low4) / (high - low), 0.5, rel_tol=0.1)
    # ... and then close to the normal interval mean +- 1.96 sd / sqrt(n)
    half = 1.96 * spread / math.sqrt(32)
    assert math.isclose(high4 - 10.0, half, rel_tol=0.1)
    assert mean_ci(np.full(4, 0.7)) == (0.7, 0.7, 0.7)  # no spread
    one = mean_ci(np.array([0.7]))
    assert one[0] == 0.7 and math.isnan(one[1]) and math.isnan(one[2])


def test_headroom_captured_is_shown_only_over_a_headroom_clear_of_zero():
    assert _captured(0.19, 0.074) == r"$19\%$"
    assert _captured(-0.93, 0.005) == r"$-93\%$"  # a real headroom, lost: shown
    assert _captured(-177.9, -0.012) == "--"  # negative headroom (the MLP's ceiling below the PID)
    assert _captured(0.5, 0.0) == "--"
    assert _captured(math.nan, 0.1) == "--"  # no ceiling
    assert _captured(1.3, 0.05, beats_ceiling=True) == r"$130\%^{*}$"  # above it: marked


def test_mean_ci_is_scipys_bca_bootstrap_of_9999_resamples_from_generator_0():
    # the documented recipe, so the interval is the same on every call: a table is a pure
    # function of its records (fails with another generator, seed or resample count)
    values = np.array([0.1, 0.2, 0.3, 0.4, 0.6, 0.9, 1.5, 2.8, 6.0])
    want = stats.bootstrap(
        (values,),
        np.mean,
        confidence_level=0.95,
        n_resamples=9999,
        method="BCa",
        rng=np.random.default_rng(0),
    ).confidence_interval
    assert mean_ci(values) == (values.mean(), want.low, want.high)
    assert mean_ci(values) == mean_ci(values.copy())


def test_two_seeds_are_enough_for_a_ci_a_paired_t_test_and_a_sign_flip():
    mean, low, high = mean_ci(np.array([1.0, 3.0]))
    assert mean == 2.0 and 1.0 <= low < mean < high <= 3.0
    # d = (1, 1.5): t = mean / (sd / sqrt 2) = 1.25 / (0.3536 / 1.414) = 5 on 1 dof
    d = np.array([1.0, 1.5])
    t = d.mean() / (d.std(ddof=1) / math.sqrt(2))
    assert math.isclose(t, 5.0)
    assert math.isclose(
        paired_p({0: 1.0, 1: 3.0}, {0: 0.0, 1: 1.5}), _t_two_sided(t, 1), rel_tol=1e-6
    )
    # +-1 +-2: |mean| 1.5 for ++ and --, 0.5 for +- and -+; observed 1.5
    assert sign_flip_p(np.array([1.0, 2.0])) == 0.5


def test_holm_caps_an_adjusted_p_at_1():
    assert holm([0.6, 0.9]) == [1.0, 1.0]  # 2 x 0.6 = 1.2, capped; 0.9 keeps the running 1
    assert holm([0.9, 0.6, 0.01]) == [1.0, 1.0, 0.03]


def test_a_spread_beyond_allclose_of_the_first_value_is_bootstrapped():
    # 0, 1e-8, 2e-8: within numpy's atol (1e-8) of the middle value, not of the first: a
    # sample with spread, so an interval of nonzero width
    _, low, high = mean_ci(np.array([0.0, 1e-8, 2e-8]))
    assert low < high


def test_where_bca_is_undefined_the_ci_is_the_percentile_interval():
    # values near 1e300: the jackknife's cubes overflow and BCa's bounds are NaN
    values = np.array([1e300, 1e300, 1.1e300])
    kwargs = {"n_resamples": 9999, "rng": np.random.default_rng(0)}
    with warnings.catch_warnings():  # scipy says BCa cannot be calculated
        warnings.simplefilter("ignore")
        bca = stats.bootstrap((values,), np.mean, method="BCa", **kwargs).confidence_interval
        kwargs["rng"] = np.random.default_rng(0)
        pct = stats.bootstrap((values,), np.mean, method="percentile", **kwargs)
    assert math.isnan(bca.low) and math.isnan(bca.high)
    _, low, high = mean_ci(values)
    assert (low, high) == (pct.confidence_interval.low, pct.confidence_interval.high)
    assert math.isfinite(low) and math.isfinite(high)


def test_a_ci_with_an_infinite_bound_is_no_ci():
    # resampled means of 1.7e308 overflow: the percentile interval is (0, inf); no bound
    # is finite on both sides, so both are NaN
    mean, low, high = mean_ci(np.array([1.7e308, 0.0, 0.0]))
    assert math.isfinite(mean) and math.isnan(low) and math.isnan(high)


def test_no_values_give_nan_without_a_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert all(math.isnan(v) for v in mean_ci(np.array([])))
        assert math.isnan(iqm(np.array([])))


def test_curve_band_is_a_percentile_bootstrap_of_999_resamples_from_generator_0():
    values = np.array([0.2, 0.5, 0.9, 1.4, 3.0])  # skewed: BCa's bounds would differ
    boot = {"n_resamples": 999, "confidence_level": 0.95}
    pct = stats.bootstrap(
        (values,), np.mean, method="percentile", rng=np.random.default_rng(0), **boot
    ).confidence_interval
    bca = stats.bootstrap(
        (values,), np.mean, method="BCa", rng=np.random.default_rng(0), **boot
    ).confidence_interval
    assert curve_band(values) == (values.mean(), pct.low, pct.high)
    assert (pct.low, pct.high) != (bca.low, bca.high)
    assert curve_band(values) == curve_band(values.copy())  # the same on every call
    # 12 distinct values: another resample count moves the percentiles
    values = np.random.default_rng(5).normal(1.0, 0.5, 12)
    pct = stats.bootstrap(
        (values,), np.mean, method="percentile", rng=np.random.default_rng(0), **boot
    ).confidence_interval
    assert curve_band(values) == (values.mean(), pct.low, pct.high)
    mean, low, high = curve_band(np.array([1.0, 2.0]))  # two seeds: a band
    assert mean == 1.5 and 1.0 <= low < high <= 2.0


def test_curve_band_of_one_seed_or_no_spread_is_the_point():
    assert curve_band(np.array([0.7])) == (0.7, 0.7, 0.7)
    flat = np.array([0.3, 0.3, 0.3])
    assert curve_band(flat) == (float(flat.mean()),) * 3
    # no spread is numpy's allclose to the first value: 1e-9 apart is none, 2e-8 is some
    close = np.array([1.0, 1.0 + 1e-9])
    assert curve_band(close) == (float(close.mean()),) * 3
    mean, low, high = curve_band(np.array([0.0, 1e-8, 2e-8]))
    assert low < high
