"""The table's statistics against their definitions and scipy's own implementations."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from mu2e_ablate.report.table import _captured, holm, iqm, mean_ci, paired_p, sign_flip_p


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


def test_iqm_mean_ci_and_paired_p():
    values = np.array([1.0, 2.0, 3.0, 4.0, 100.0, -50.0, 5.0, 6.0])
    assert math.isclose(iqm(values), stats.trim_mean(values, 0.25))
    mean, low, high = mean_ci(np.arange(9.0))
    assert low < mean == 4.0 < high
    a, b = {s: float(s) for s in range(6)}, {s: float(s) + 0.5 + 0.1 * (s % 2) for s in range(6)}
    assert math.isclose(paired_p(a, b), stats.ttest_rel(list(a.values()), list(b.values())).pvalue)


def test_headroom_captured_is_shown_only_over_a_headroom_clear_of_zero():
    assert _captured(0.19, 0.074) == r"$19\%$"
    assert _captured(-0.93, 0.005) == r"$-93\%$"  # a real headroom, lost: shown
    assert _captured(-177.9, -0.012) == "--"  # negative headroom (the MLP's ceiling below the PID)
    assert _captured(0.5, 0.0) == "--"
    assert _captured(math.nan, 0.1) == "--"  # no ceiling
