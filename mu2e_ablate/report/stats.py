"""The statistics of the tables and figures, over setting seeds: a mean's bootstrap CI, the
paired tests of one row against another (t-test, exact sign flip), the Holm adjustment over
a table's tests, and the interquartile mean.

A table has few seeds (9 in the paper's) and no reason to assume them normal, so a CI is a
bootstrap over seeds and every test between rows pairs them by seed: both rows ran on the
same spills against the same tuned PID, and pairing removes the seed-to-seed spread they
share. Every resample comes from a fixed generator, so a table is a pure function of its
records.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy import stats


def mean_ci(values: np.ndarray) -> tuple[float, float, float]:
    """Mean over seeds and its 95 % bootstrap confidence interval: ``(mean, low, high)``.

    ``scipy.stats.bootstrap`` of the mean, 9,999 resamples from ``default_rng(0)``, BCa
    (bias-corrected and accelerated: it corrects the percentile interval for the bias and skew
    of the bootstrap distribution, which are not small with 9 seeds); the percentile method
    where BCa is undefined (a near-constant sample);
    NaN bounds with fewer than 2 seeds, and ``(mean, mean, mean)`` with no spread, where the
    bootstrap is degenerate.
    """
    values = np.asarray(values, dtype=float)
    mean = float(values.mean()) if values.size else math.nan
    if values.size < 2:
        return mean, math.nan, math.nan
    if np.allclose(values, values[0]):  # no spread: the bootstrap is degenerate
        return mean, mean, mean
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = stats.bootstrap(
                (values,),
                np.mean,
                confidence_level=0.95,
                n_resamples=9999,
                method=method,
                rng=np.random.default_rng(0),
            )
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if math.isfinite(low) and math.isfinite(high):
            return mean, low, high
    return mean, math.nan, math.nan


def curve_band(values: np.ndarray) -> tuple[float, float, float]:
    """Mean over seeds and its 95 % bootstrap band, ``(mean, low, high)``, for one point of a
    learning curve: percentile method, 999 resamples from ``default_rng(0)`` (a band drawn at
    every curve point needs to be cheap, not BCa-exact); ``(mean, mean, mean)`` with fewer
    than 2 seeds or no spread."""
    if values.size < 2 or np.allclose(values, values[0]):
        return float(values.mean()), float(values.mean()), float(values.mean())
    res = stats.bootstrap(
        (values,), np.mean, n_resamples=999, method="percentile", rng=np.random.default_rng(0)
    )
    return (
        float(values.mean()),
        float(res.confidence_interval.low),
        float(res.confidence_interval.high),
    )


def paired_p(row: dict[int, float], reference: dict[int, float]) -> float:
    """Two-sided paired t-test (``scipy.stats.ttest_rel``) of a row's values against the
    reference row's, both keyed by seed, on the seeds both have.

    Paired, because both rows ran on each seed's same spills and PID; 1.0 where the rows are
    equal on every shared seed (the t statistic is undefined there), NaN below 2 shared seeds.
    """
    seeds = sorted(set(row) & set(reference))
    if len(seeds) < 2:
        return math.nan
    a, b = np.array([row[s] for s in seeds]), np.array([reference[s] for s in seeds])
    if np.allclose(a, b):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(stats.ttest_rel(a, b).pvalue)


def holm(p_values: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values, in the order given.

    A table tests every row against the reference at once; Holm's step-down keeps the chance
    of any false rejection at or below the level without assuming the tests independent (they
    are not: they share the reference row), and rejects more than plain Bonferroni. NaN
    entries (rows with no test) stay NaN and do not count.
    """
    finite = [(p, i) for i, p in enumerate(p_values) if math.isfinite(p)]
    out = [math.nan] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(finite)):
        running = max(running, min(1.0, (len(finite) - rank) * p))
        out[i] = running
    return out


def sign_flip_p(diff: np.ndarray) -> float:
    """Exact two-sided sign-flip (paired permutation) test of mean(diff) = 0: the share of
    the 2^n sign patterns whose |mean| is at least the observed one.

    Beside the t-test because it assumes only that each seed's difference is symmetric about
    0 under the null, not normal; exact (every pattern, no sampling), which 9 seeds (512
    patterns) afford. NaN below 2 differences.
    """
    n = diff.size
    if n < 2:
        return math.nan
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1)
    means = np.abs((signs * diff[:, None]).mean(axis=0))
    return float(np.mean(means >= abs(diff.mean()) - 1e-12))


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (``scipy.stats.trim_mean``, 25 % cut
    each side), robust to one diverged seed in a way the mean is not (Agarwal et al. 2021,
    "Deep RL at the edge of the statistical precipice"); NaN with no values."""
    return float(stats.trim_mean(values, 0.25)) if values.size else math.nan
