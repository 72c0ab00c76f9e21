"""The judgement of a calibration: could the fitted machine have given the measured spills?

A Monte Carlo goodness-of-fit test of the fit against its own null distribution.

**The statistics.** Of N spills: the matched statistics of the fit (``fit.summary``: the mean
log power at each line of the fitted machine, the mean log noise floor in each octave band,
the mean band shares, the median SDF and, where the fit matched them, the variance and the
covariance of the lines' log powers) and three kinds the fit does not match but a wrong model
moves (``EnvelopeAndDrift``): each line's frequency offset (the phase it drifts by over the
spill: lines off their frequency) and the lines' common relative offset (a mains off its
nominal value), the mean relative slope and the mean curvature of the spill's envelope (a
slow drift of the rate). Each is a residual
r_i = (s_i - m_i) / e_i: m_i the same statistic of a reference batch of ``REFERENCE_SPILLS``
spills of the fitted machine (its settings moment-matched as the fit's own batch, its seeds
disjoint from it), e_i the standard error of N spills' statistic: ``fit.standard_errors``'s
for the matched ones (weights 1: the fit's extra weights on the shares and the SDF of few
spills say what the fit must reproduce, not how far a sample strays), the reference batch's
spread over sqrt(N) for the others (a ratio of sums by the delta method).

**The chi^2.** T = |P r|^2, P the projection onto the complement of the columns of the
Jacobian dr/dtheta of the fitted keys (the fit's own parameters, ``fit._Model``, by finite
differences on the reference batch with common random numbers; a key at its bound is left
out, as the bounded fit could not move it): the residual a linearised (Gauss-Newton) refit
from the fitted keys would leave.

**The null.** ``replicates`` samples of N spills of the fitted machine (distinct setting seeds
from ``JUDGE_SETTING_SEED``, or N spills of one setting each when the measured spills are of
one setting), drawn as ``sim.draw_disturbance`` draws them and reduced to T_j exactly as the
measured spills are. The p-value is the Monte Carlo one, p = (1 + #{T_j >= T}) / (R + 1); a
statistic's pull is its residual less the replicates' mean, over their spread. The statistics
are correlated (the shares sum to 1, the SDF follows the lines and the floor), so T is no
chi^2 of a known dof; its null is what the replicates give (measured, 32 spills of the mu2e
preset: a mean of 9.8 after the refit, 25.5 before it, for 28 statistics and 10 keys).

**What is corrected, what is not.** The measured spills were fitted, the replicates are not:
a fit takes about one degree of freedom per key from its chi^2, so replicates judged at the
fitted keys would give a T too large, a p-value too large: a test conservative for the fitted
dof. The projection gives every replicate, linearised, the refit the measured spills had.
Left uncorrected, each making the test conservative still: the fit's choice of the lines
present (its first stage) is not redone on the replicates, and the refit is linear (a
curvature of second order in the keys' errors). The test is of the fitted machine as a whole,
with the keys the fit left at the base preset's values (the ramp, the jitter without
``--one-setting``): a machine that differs in one of those fails it as one that differs in a
fitted key does.

**Resolution and cost.** R = ``replicates_for(N)``: 999 up to 65 spills, then as many as
``SPILL_BUDGET`` simulated spills allow, at least 199. The p-value moves in steps of
1 / (R + 1); a fit is poor below ``THRESHOLD`` = 0.01, ten steps at R = 999 (refused when at
most 8 of the 999 replicates reach its T: a level of 0.009, the Monte Carlo error of a p of
0.01 being 0.003), two at R = 199 (refused when none does: a level of 0.005). The wrong
models of ``tools/judge_threshold.py`` sit at or near the smallest p there is. The cost is
R x N spills simulated once (32 spills: 31,968 spills, about 6 s on this machine), the
reference batch and one batch of it per fitted key for the Jacobian.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from mu2e_ablate.calibration import fit as fitting
from mu2e_ablate.calibration.forward import SpillSampler, matmul
from mu2e_ablate.calibration.spectrum import SpectrumAnalyser, normalised
from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.disturbance import Episode
from mu2e_ablate.sim.seeding import Purpose

MAX_REPLICATES, MIN_REPLICATES = 999, 199
"""Replicates of the null (``replicates_for``; the p-value's steps are 1 / (R + 1))."""
SPILL_BUDGET = 2**16
"""Spills the null may simulate (R x N) before R falls below ``MAX_REPLICATES``: 65,536
spills, about 12 s here."""
THRESHOLD = 0.01
"""A fit whose p-value is below this is poor (``tools/judge_threshold.py``: the round trip's
own fits pass it in at least 19 of 20 fresh samples; docs/calibration.md)."""
REFERENCE_SPILLS = 256
"""Spills of the reference batch: the model's mean of each statistic and its spread."""
JUDGE_SETTING_SEED = 2_000_000
"""First setting seed of the judgement's spills: above every seed of the fit's batches
(``fit.FIT_SETTING_SEED`` plus at most 4,096, the jitter's settings plus 8 x 7,919) and far
from a study's."""
STEP = 0.05
"""Finite-difference step of the Jacobian in the fit's parameters (log units for the
amplitudes and times: 5 %; the log-normal spreads themselves)."""
CHUNK_SPILLS = 512
"""Most spills simulated at once (memory: each holds tune tables of 4,301 samples)."""

Observe = Callable[[np.ndarray], np.ndarray]
"""The monitor's sampling applied to simulated spills, (B, n_steps) -> (B, n_steps)."""


@dataclass
class StatisticPull:
    """One statistic of the measured spills against the fitted machine's null."""

    name: str
    measured: float
    expected: float
    """The statistic of the reference batch of the fitted machine."""
    pull: float
    """(measured residual - the replicates' mean) / their spread: 0 for a statistic the
    machine reproduces, about a standard normal over replicates."""


@dataclass
class Judgement:
    """The outcome of ``judge`` (see the module docstring)."""

    p_value: float
    statistic: float
    """T of the measured spills: the chi^2 after the linearised refit."""
    null: np.ndarray
    """T of each replicate, shape (R,)."""
    pulls: list[StatisticPull]
    threshold: float
    n_spills: int
    seconds: float
    refitted: list[str] = field(default_factory=list)
    """The fitted keys the linearised refit moves."""
    null_residuals: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """Each replicate's residuals r (before the refit), shape (R, statistics)."""
    residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The measured spills' residuals r (before the refit), shape (statistics,)."""

    @property
    def replicates(self) -> int:
        return int(self.null.size)

    @property
    def passed(self) -> bool:
        return self.p_value >= self.threshold

    @property
    def verdict(self) -> str:
        return "good" if self.passed else "poor"

    def worst(self, count: int = 3) -> list[StatisticPull]:
        """The ``count`` statistics farthest from their null, by |pull|."""
        return sorted(self.pulls, key=lambda p: -abs(p.pull))[:count]

    def worst_text(self, count: int = 3) -> str:
        return "; ".join(
            f"{p.name} {p.measured:.4g} against {p.expected:.4g} ({p.pull:+.1f} sigma)"
            for p in self.worst(count)
        )

    def null_text(self) -> str:
        """T against its null, in words."""
        return (
            f"chi2 {self.statistic:.1f} against {self.replicates} simulated samples of "
            f"{self.n_spills} spill(s) of the fitted machine (median {np.median(self.null):.1f}, "
            f"99th percentile {np.percentile(self.null, 99):.1f})"
        )

    def line(self) -> str:
        """One line: the p-value, T against its null, the worst statistics."""
        return (
            f"judgement: p = {self.p_value:.3g} ({self.verdict}; threshold {self.threshold:g}), "
            f"{self.null_text()}; worst statistics: {self.worst_text()}"
        )


class EnvelopeAndDrift:
    """What the fit does not match, per spill: each line's phase drift over the spill and the
    envelope's slope and curvature, from one least-squares fit of x (the spill normalised as
    ``spectrum`` normalises it) by a quadratic envelope plus, at each line f, sin, cos,
    u sin and u cos (u the time on [-1, 1]). A line A sin(2 pi (f + df) t + phi) gives
    u sin, u cos coefficients (c, d) with a d - b c = pi df T (a^2 + b^2) (T the spill's
    length; a, b its sin, cos ones), and an amplitude that changes along the spill none.

    The lines' common relative offset (the mains off its nominal value moves every harmonic
    by the same fraction) is their offsets over their frequencies, weighted by the inverse
    of their variances as the reference batch gives them: one statistic that takes the
    evidence of every line, where each line's own offset takes its own."""

    def __init__(self, analyser: SpectrumAnalyser, reference: np.ndarray, n_measured: int) -> None:
        m = analyser.n_bins - analyser.fill_bins
        self.fill_bins, self.harmonics_hz = analyser.fill_bins, analyser.harmonics_hz
        t_s = (np.arange(m) + 0.5) * analyser.step_ms * 1e-3
        self.length_s = m * analyser.step_ms * 1e-3
        u = 2.0 * t_s / t_s[-1] - 1.0
        columns = [np.ones(m), u, u * u]
        for f in self.harmonics_hz:
            s, c = np.sin(2.0 * np.pi * f * t_s), np.cos(2.0 * np.pi * f * t_s)
            columns += [s, c, u * s, u * c]
        self.pseudo_inverse_t = np.ascontiguousarray(np.linalg.pinv(np.stack(columns, 1)).T)
        # standard errors of n_measured spills' statistics from the reference batch (the
        # offsets' by the delta method for a ratio of sums), its own error included
        cross, power, envelope = self._per_spill(reference)
        ratio = cross.sum(axis=0) / power.sum(axis=0)
        scale = math.sqrt(1.0 / n_measured + 1.0 / reference.shape[0])
        offset_error = (
            (cross - ratio * power).std(axis=0) / power.mean(axis=0) / (np.pi * self.length_s)
        )
        offset_error = np.maximum(offset_error * scale, 1e-12)
        information = np.sum((offset_error / np.asarray(self.harmonics_hz)) ** -2.0)
        if information > 0.0:
            self.weights = (offset_error / np.asarray(self.harmonics_hz)) ** -2.0 / information
            common_error = 1.0 / math.sqrt(float(information))
        else:  # a machine without lines: the common offset is 0, as the model's
            self.weights, common_error = np.zeros(0), 1.0
        self.errors = np.concatenate(
            [
                offset_error,
                [100.0 * common_error],
                np.maximum(envelope.std(axis=0) * scale, 1e-12),
            ]
        )

    def _per_spill(self, rate: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a d - b c, a^2 + b^2 per line: (N, K); slope, curvature: (N, 2))."""
        coefficients = matmul(normalised(rate, self.fill_bins), self.pseudo_inverse_t)
        a, b = coefficients[:, 3::4], coefficients[:, 4::4]
        c, d = coefficients[:, 5::4], coefficients[:, 6::4]
        return (
            a * d - b * c,
            a * a + b * b,
            np.stack([2.0 * coefficients[:, 1], coefficients[:, 2]], axis=1),
        )

    def statistics(self, rate: np.ndarray) -> np.ndarray:
        """Each line's frequency offset [Hz] (its spills' a d - b c over their a^2 + b^2,
        over pi T), the lines' common relative offset [%], the mean envelope slope (relative
        change over the spill) and curvature."""
        cross, power, envelope = self._per_spill(rate)
        offset = cross.sum(axis=0) / np.maximum(power.sum(axis=0), 1e-300)
        offset = offset / (np.pi * self.length_s)
        common = 100.0 * float(np.sum(self.weights * offset / np.asarray(self.harmonics_hz)))
        return np.concatenate([offset, [common], envelope.mean(axis=0)])

    def names(self) -> list[str]:
        return [f"line frequency offset {f:g} Hz" for f in self.harmonics_hz] + [
            "lines' common frequency offset [%]",
            "envelope slope",
            "envelope curvature",
        ]


def replicates_for(n_spills: int) -> int:
    """R for N measured spills: ``MAX_REPLICATES`` within ``SPILL_BUDGET``, never fewer than
    ``MIN_REPLICATES`` (the module docstring: the threshold's resolution)."""
    return int(np.clip(SPILL_BUDGET // max(n_spills, 1), MIN_REPLICATES, MAX_REPLICATES))


def _simulate(
    sim: SimConfig, episodes: Sequence[Episode], observe: Observe | None, *, moment_matched: bool
) -> np.ndarray:
    rate = SpillSampler(sim, episodes, moment_matched=moment_matched).spills(sim)
    return rate if observe is None else observe(rate)


def _replicate_episodes(first: int, n_spills: int, one_setting: bool) -> list[Episode]:
    """One replicate's spills: N settings from ``first``, or N spills of setting ``first``."""
    if one_setting:
        return [Episode(first, Purpose.TUNE, i) for i in range(n_spills)]
    return [Episode(first + i, Purpose.TUNE, 0) for i in range(n_spills)]


def _analyser(sim: SimConfig, detrend: bool) -> SpectrumAnalyser:
    """The fit's analyser at the fitted machine's lines (``detrend`` as the fit had it)."""
    return SpectrumAnalyser(
        sim.n_steps, sim.step_ms, sim.fill_bins, tuple(sim.ripple_hz), detrend=detrend
    )


def judge(
    spills: np.ndarray,
    sim: SimConfig,
    *,
    fit_spreads: bool,
    one_setting: bool = False,
    replicates: int | None = None,
    threshold: float = THRESHOLD,
    observe: Observe | None = None,
    detrend: bool = False,
    refit: bool = True,
) -> Judgement:
    """Judge the machine ``sim`` on measured spills (the module docstring).

    Args:
        spills: the measured spill rate per control step, shape (N, sim.n_steps) [any scale].
        sim: the fitted machine; its ``ripple_hz`` are the lines whose statistics are judged.
        fit_spreads: the fit matched the lines' log-power variance and covariance (from
            ``fit.FitOptions.min_spills_for_spread`` spills of several settings).
        one_setting: the spills are of one setting: each replicate is too.
        replicates: R, the null's samples (None: ``replicates_for(N)``).
        threshold: the p-value below which the fit is poor.
        observe: the monitor's sampling applied to every simulated spill (None: observed at
            the control bin, as ``forward.SpillSampler`` gives them).
        detrend: the fit's analyser removed each spill's trend before the SDF and shares.
        refit: apply the linearised refit (off: T at the fitted keys, conservative by the
            fitted dof).
    """
    started = time.perf_counter()
    spills = np.atleast_2d(np.asarray(spills, dtype=float))
    n_spills = spills.shape[0]
    replicates = replicates_for(n_spills) if replicates is None else replicates
    analyser = _analyser(sim, detrend)
    reference_episodes = [
        Episode(JUDGE_SETTING_SEED + i, Purpose.TUNE, 0) for i in range(REFERENCE_SPILLS)
    ]
    reference_rate = _simulate(sim, reference_episodes, observe, moment_matched=True)
    reference = analyser.statistics(reference_rate)
    extra = EnvelopeAndDrift(analyser, reference_rate, n_spills)

    def vector(rate: np.ndarray) -> np.ndarray:
        matched = fitting.summary(analyser.statistics(rate), fit_spreads)
        return np.concatenate([matched, extra.statistics(rate)])

    centre = vector(reference_rate)
    errors = np.concatenate(
        [
            fitting.standard_errors(reference, n_spills, REFERENCE_SPILLS, fit_spreads, 1.0, 1.0),
            extra.errors,
        ]
    )
    jacobian, refitted = np.zeros((centre.size, 0)), list[str]()
    if refit:
        jacobian, refitted = _jacobian(sim, reference_episodes, vector, fit_spreads, observe)
        jacobian = jacobian / errors[:, None]
    basis = np.linalg.qr(jacobian)[0] if jacobian.shape[1] else jacobian

    def chi2(r: np.ndarray) -> float:
        left = r - basis @ (basis.T @ r)
        return float(left @ left)

    measured = (vector(spills) - centre) / errors
    null_residuals = np.empty((replicates, centre.size))
    per_chunk = max(CHUNK_SPILLS // n_spills, 1)
    first = JUDGE_SETTING_SEED + REFERENCE_SPILLS
    stride = 1 if one_setting else n_spills
    for start in range(0, replicates, per_chunk):
        rows = range(start, min(start + per_chunk, replicates))
        episodes = [
            e for j in rows for e in _replicate_episodes(first + j * stride, n_spills, one_setting)
        ]
        rate = _simulate(sim, episodes, observe, moment_matched=False)
        for j, block in zip(rows, rate.reshape(len(rows), n_spills, -1)):
            null_residuals[j] = (vector(block) - centre) / errors
    null = np.array([chi2(r) for r in null_residuals])
    statistic = chi2(measured)
    spread = np.maximum(null_residuals.std(axis=0), 1e-12)
    observed = vector(spills)
    names = fitting.summary_names(analyser, fit_spreads) + extra.names()
    pulls = [
        StatisticPull(name, float(s), float(m), float((r - mu) / sd))
        for name, s, m, r, mu, sd in zip(
            names, observed, centre, measured, null_residuals.mean(axis=0), spread
        )
    ]
    return Judgement(
        p_value=(1.0 + float(np.sum(null >= statistic))) / (replicates + 1.0),
        statistic=statistic,
        null=null,
        pulls=pulls,
        threshold=threshold,
        n_spills=n_spills,
        seconds=time.perf_counter() - started,
        refitted=refitted,
        null_residuals=null_residuals,
        residuals=measured,
    )


def _jacobian(
    sim: SimConfig,
    episodes: Sequence[Episode],
    vector: Callable[[np.ndarray], np.ndarray],
    fit_spreads: bool,
    observe: Observe | None,
) -> tuple[np.ndarray, list[str]]:
    """d vector / d theta of the fitted keys not at a bound, shape (statistics, keys), by
    forward differences on the spills ``episodes`` (common random numbers), and the keys."""
    model = fitting._Model(sim, tuple(sim.ripple_hz), fit_spreads, 1)
    theta = model.vector(sim)
    lower, upper = model.bounds()
    sampler = SpillSampler(model.config(theta), episodes, moment_matched=True)

    def at(values: np.ndarray) -> np.ndarray:
        rate = sampler.spills(model.config(values))
        return vector(rate if observe is None else observe(rate))

    centre = at(theta)
    columns, names = [], []
    for k, name in enumerate(model.names):
        up, down = upper[k] - theta[k] > 2 * STEP, theta[k] - lower[k] > 2 * STEP
        if not (up and down):  # at (or by) a bound: the bounded fit could not move it
            continue
        moved = theta.copy()
        moved[k] += STEP
        columns.append((at(moved) - centre) / STEP)
        names.append(name)
    if not columns:
        return np.zeros((centre.size, 0)), names
    return np.stack(columns, axis=1), names


def judge_fit(
    fit: fitting.CalibrationFit,
    *,
    one_setting: bool = False,
    replicates: int | None = None,
    threshold: float = THRESHOLD,
    observe: Observe | None = None,
) -> Judgement:
    """``judge`` of a ``fit.calibrate`` outcome on its own measured spills, the simulated
    spills sampled as the fit sampled its own (``fit.sampling``) unless ``observe`` says how."""
    if observe is None and fit.sampling is not None:
        matrix = fit.sampling.matrix(fit.sim.n_steps, fit.sim.step_ms)
        observation_t = np.ascontiguousarray(matrix.T)

        def observe(rate: np.ndarray) -> np.ndarray:
            return matmul(rate, observation_t)

    return judge(
        fit.measured_rate,
        fit.sim,
        fit_spreads="ripple_line_sigma" not in fit.fixed,
        one_setting=one_setting,
        replicates=replicates,
        threshold=threshold,
        observe=observe,
        detrend=fit.analyser.detrend,
    )
