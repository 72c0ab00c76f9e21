"""The fit: the disturbance keys of ``sim`` whose simulated spills match measured ones.

Estimator: simulated moment matching. A fixed batch of ``FitOptions.sim_spills`` unregulated
spills of distinct setting seeds (their random numbers drawn once, ``forward.SpillSampler``)
is simulated under candidate keys, reduced to the statistics of ``spectrum`` (the mean log
power at each candidate harmonic, the mean log noise floor in octave bands, the mean band
shares, the median SDF, and with several spills the spread of the line powers), and the keys
are found by weighted nonlinear least squares (``scipy.optimize.least_squares``, trust-region
reflective, finite-difference Jacobian). Each residual is (simulated - measured) / its
standard error, the error the model itself predicts for a mean over the measured spills
(the spread over the simulated spills / sqrt(N), plus the simulation's own); the band shares
and the median SDF can be given extra weight (``FitOptions``: the SDF is, 3x).
Why this and not a fit of the PSD by a formula: the spill is a strongly nonlinear function
of the tune (the running maximum clips the flux to zero in every ripple period at SDF 0.6,
which moves power between harmonics and bands), so only the simulator itself maps keys to
spectra; with common random numbers that map is smooth and a Jacobian costs one batch per
key. Gradient descent through the torch simulator was the other option (docs/calibration.md
compares them).

Like with like: the candidate harmonics are those of the mains frequency found from the
spills (``spectrum.search_mains``, the model's own offset removed), each line started from the
power measured at it; a monitor sampled coarser than the control step has its sampling
(``spill_file.Sampling``) applied to every simulated spill before any statistic; the shares
and the SDF are of the spills less a quadratic trend each (measured and simulated alike), and
the slow power that trend and the residual below the lowest line carry is reported against
the model's (``DriftCheck``), not fitted.

Two stages: every candidate harmonic is fitted with the spreads fixed; a harmonic whose
removal costs less than ``FitOptions.line_chi2`` in chi^2 is absent; the present ones are
refitted, with the log-normal spreads between settings when there are at least
``FitOptions.min_spills_for_spread`` spills. What no statistic of unlabelled spills
identifies stays at the base preset's value and is listed as fixed, with the reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from mu2e_ablate.calibration.drift import DriftCheck, drift_check
from mu2e_ablate.calibration.forward import FIT_SETTING_SEED, SpillSampler, matmul
from mu2e_ablate.calibration.jitter import (
    JITTER_KEYS,
    debiased_jitter,
    jitter_estimates,
    jitter_values,
)
from mu2e_ablate.calibration.spectrum import (
    MainsEstimate,
    SpectrumAnalyser,
    SpillStatistics,
    band_names,
    mains_estimate,
    not_searched,
    search_mains,
)
from mu2e_ablate.calibration.spill_file import Sampling
from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.disturbance import Episode
from mu2e_ablate.sim.seeding import Purpose

FEW_SPILLS_WEIGHT = 10.0
"""Extra weight of the band shares and the median SDF when the spills are too few for a
distribution (fewer than ``FitOptions.min_spills_for_spread``): then the preset must
reproduce those spills' own figures, to a third of the spread the model gives them, and the
line powers and noise floor are fitted as far as that allows. From many spills every
statistic has its own standard error, and an extra weight would pull the lines towards the
sampling error of the few statistics it favours (measured: docs/calibration.md)."""
MIN_LINE_TUNE = 1e-8
"""Lower bound of a line's fitted amplitude [unit tune] (the fit runs in log amplitude)."""
FIXED_REASONS = {
    "episode_amplitude_jitter": "spill-to-spill jitter of one setting is not told apart from "
    "the spread between settings by spills whose setting is unknown (--one-setting: spills "
    "of one setting, whose spread is the jitter)",
    "episode_phase_jitter": "the same: it needs several spills of one setting, synchronised",
    "episode_timing_jitter_ms": "the same as the phase jitter",
    "initial_circulating": "the extracted fraction and the initial circulating fraction set "
    "the ramp; a rate normalised to its mean does not fix them (the envelope's slope is "
    "reported as a residual instead)",
    "extracted_fraction": "as initial_circulating",
}
"""Keys the fit never moves, and why (the base preset's values are kept)."""


@dataclass(frozen=True)
class FitOptions:
    """Settings of one calibration."""

    mains_hz: float = 60.0
    """Nominal mains frequency [Hz]: the candidate lines are the harmonics of the frequency
    found near it (``mains_search``)."""
    mains_search: float = 0.0
    """Half-width of the mains search, relative to ``mains_hz`` (0, the default: the lines at
    harmonics of ``mains_hz`` itself; ``MAINS_SEARCH`` = 0.02 the width the search is made
    for). Opt-in: on round trips of data at exactly 60 Hz the search put the mains at
    60.16-60.23 Hz in 7 of 20 (mu2e, 32 spills; ``tools/judge_threshold.py``), which the
    judgement rightly refuses; at 0 a mains off its nominal value is refused by the
    judgement on the lines' common frequency offset, whose message names this option."""
    max_harmonic: int = 16
    """Candidate harmonics 1 .. max_harmonic (60 .. 960 Hz at 60 Hz mains)."""
    sim_spills: int = 256
    """Simulated spills per evaluation of the model (distinct setting seeds)."""
    min_spills_for_spread: int = 8
    """Fewest measured spills from which the log-normal spreads are fitted."""
    line_chi2: float = 9.0
    """chi^2 a harmonic must explain to be kept (3 standard errors)."""
    max_evaluations: int = 60
    """Least-squares steps allowed per stage (each costs one model evaluation, and one per
    fitted key for its Jacobian); a stage that needs more did not converge."""
    tolerance: float = 1e-4
    """Relative change of chi^2 and of the keys below which a stage has converged."""
    share_weight: float | None = None
    """Extra weight of the band shares; None: 1 (their standard error, as every other
    statistic) from ``min_spills_for_spread`` spills on, ``FEW_SPILLS_WEIGHT`` below."""
    sdf_weight: float | None = None
    """Extra weight of the median SDF; None: as ``share_weight``."""
    one_setting: bool = False
    """The spills are of one machine setting (consecutive spills of one day, say): the
    spill-to-spill jitter is estimated from them (``jitter_estimates``) and the spreads
    between settings stay the base preset's."""
    detection_spills: int = 64
    """Simulated spills per evaluation in stage 1 (which harmonics are present)."""


@dataclass
class FittedKey:
    """One fitted key: its value and, where the fit gives one, a 1-sigma uncertainty."""

    key: str
    value: float
    uncertainty: float | None
    unit: str
    note: str = ""


@dataclass
class Residual:
    """One matched statistic: measured, fitted, its standard error and the pull."""

    name: str
    measured: float
    fitted: float
    error: float

    @property
    def pull(self) -> float:
        return (self.fitted - self.measured) / self.error


@dataclass
class CalibrationFit:
    """The outcome of ``calibrate``."""

    sim: SimConfig
    keys: list[FittedKey]
    residuals: list[Residual]
    chi2: float
    dof: int
    converged: bool
    message: str
    n_spills: int
    lines_dropped: list[float]
    fixed: dict[str, str]
    seconds: float
    evaluations: int
    measured: SpillStatistics
    fitted_statistics: SpillStatistics
    analyser: SpectrumAnalyser
    measured_rate: np.ndarray
    """The measured spills, shape (N, n_steps)."""
    simulated_rate: np.ndarray
    """The fitted preset's simulated spills (the fit's own batch), shape (B, n_steps)."""
    history: list[str] = field(default_factory=list)
    mains: MainsEstimate | None = None
    """The mains frequency found from the spills (the lines sit at its harmonics)."""
    sampling: Sampling | None = None
    """The monitor's sampling applied to the simulated spills (None: binned as recorded)."""
    drift: DriftCheck | None = None
    """The measured power below the lowest line against the fitted model's."""

    def residual(self, name: str) -> Residual:
        return next(r for r in self.residuals if r.name == name)


class _Model:
    """Statistics of the simulated spills as a function of a parameter vector, the spills
    observed as the monitor samples them (``observation``: the (n_steps, n_steps) map of
    ``Sampling.matrix``, None for a monitor binned as the control step)."""

    def __init__(
        self,
        base: SimConfig,
        harmonics_hz: tuple[float, ...],
        fit_spreads: bool,
        sim_spills: int,
        on_evaluation: Callable[[], None] | None = None,
        observation: np.ndarray | None = None,
    ) -> None:
        self.on_evaluation = on_evaluation
        self.observation = observation
        self.observation_t = None if observation is None else np.ascontiguousarray(observation.T)
        self.base = replace(
            base, ripple_hz=list(harmonics_hz), ripple_tune=[0.0] * len(harmonics_hz)
        )
        self.harmonics_hz = harmonics_hz
        self.fit_spreads = fit_spreads
        episodes = [Episode(FIT_SETTING_SEED + i, Purpose.TUNE, 0) for i in range(sim_spills)]
        self.sampler = SpillSampler(self.base, episodes, moment_matched=True)
        self.analyser = SpectrumAnalyser(
            base.n_steps, base.step_ms, base.fill_bins, harmonics_hz, detrend=True
        )
        self.evaluations = 0

    def observed(self, rate: np.ndarray) -> np.ndarray:
        """Simulated spills (B, n_steps) as the monitor records them."""
        return rate if self.observation_t is None else matmul(rate, self.observation_t)

    def spills(self, cfg: SimConfig, *, observed: bool = True) -> np.ndarray:
        """The batch's spills under ``cfg`` as the monitor records them (``observed``: with
        its noise)."""
        return self.observed(self.sampler.spills(cfg, observed=observed))

    @property
    def names(self) -> list[str]:
        names = [f"ln ripple_tune[{f:g} Hz]" for f in self.harmonics_hz]
        names += ["ln noise_tune_rms", "ln noise_tau_ms", "ln monitor_noise"]
        return names + (["ripple_line_sigma", "ripple_overall_sigma"] if self.fit_spreads else [])

    def vector(self, cfg: SimConfig) -> np.ndarray:
        values = [math.log(max(a, MIN_LINE_TUNE)) for a in cfg.ripple_tune]
        values += [
            math.log(max(cfg.noise_tune_rms, 1e-9)),
            math.log(cfg.noise_tau_ms),
            math.log(max(cfg.monitor_noise, 1e-5)),
        ]
        if self.fit_spreads:
            values += [cfg.ripple_line_sigma, cfg.ripple_overall_sigma]
        return np.asarray(values)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        k = len(self.harmonics_hz)
        lower = [math.log(MIN_LINE_TUNE)] * k + [math.log(1e-9), math.log(0.02), math.log(1e-5)]
        upper = [math.log(5e-3)] * k + [math.log(1e-3), math.log(20.0), math.log(0.5)]
        if self.fit_spreads:
            lower += [0.0, 0.0]
            upper += [1.5, 1.5]
        return np.asarray(lower), np.asarray(upper)

    def config(self, theta: np.ndarray) -> SimConfig:
        k = len(self.harmonics_hz)
        values: dict[str, Any] = {
            "ripple_tune": [float(v) for v in np.exp(theta[:k])],
            "noise_tune_rms": float(np.exp(theta[k])),
            "noise_tau_ms": float(np.exp(theta[k + 1])),
            "monitor_noise": float(np.exp(theta[k + 2])),
        }
        if self.fit_spreads:
            values["ripple_line_sigma"] = float(theta[k + 3])
            values["ripple_overall_sigma"] = float(theta[k + 4])
        return replace(self.base, **values)

    def statistics(self, cfg: SimConfig) -> SpillStatistics:
        self.evaluations += 1
        if self.on_evaluation is not None:
            self.on_evaluation()
        return self.analyser.statistics(self.spills(cfg))


def summary(stats: SpillStatistics, fit_spreads: bool) -> np.ndarray:
    """The matched statistics of N spills, in the order of ``summary_names``."""
    parts = [
        stats.log_line_power.mean(axis=0),
        stats.log_floor_power.mean(axis=0),
        stats.shares.mean(axis=0),
        [float(np.median(stats.sdf))],
    ]
    if fit_spreads:
        logs = stats.log_line_power
        cov = np.cov(logs, rowvar=False)
        off = cov[np.triu_indices_from(cov, k=1)]
        parts += [[float(np.mean(np.diag(cov))), float(np.mean(off))]]
    return np.concatenate([np.asarray(p, dtype=float) for p in parts])


def summary_names(analyser: SpectrumAnalyser, fit_spreads: bool) -> list[str]:
    names = [f"log line power {f:g} Hz" for f in analyser.harmonics_hz]
    names += [f"log noise floor {b}" for b in analyser.floor_band_names()]
    names += [f"band share {b}" for b in band_names()]
    names += ["median SDF"]
    if fit_spreads:
        names += ["line log-power variance", "line log-power covariance"]
    return names


def standard_errors(
    simulated: SpillStatistics,
    n_measured: int,
    n_simulated: int,
    fit_spreads: bool,
    share_weight: float,
    sdf_weight: float,
) -> np.ndarray:
    """The standard error of each matched statistic of ``n_measured`` spills, as the model
    predicts it from its own spread over ``simulated``, plus the simulation's own error;
    the shares and the median SDF divided by their extra weights."""
    scale = math.sqrt(1.0 / n_measured + 1.0 / n_simulated)
    lines = simulated.log_line_power.std(axis=0) * scale
    floors = simulated.log_floor_power.std(axis=0) * scale
    shares = np.maximum(simulated.shares.std(axis=0), 1e-3) * scale / share_weight
    sdf = max(float(simulated.sdf.std()), 1e-3) * 1.2533 * scale / sdf_weight
    parts = [lines, floors, shares, [sdf]]
    if fit_spreads:
        cov = np.cov(simulated.log_line_power, rowvar=False)
        variance = float(np.mean(np.diag(cov)))
        covariance = float(np.mean(cov[np.triu_indices_from(cov, k=1)]))
        dof = max(n_measured - 1, 1)
        parts += [
            [
                variance * math.sqrt(2.0 / dof),
                math.sqrt((variance**2 + covariance**2) / dof),
            ]
        ]
    return np.concatenate([np.asarray(p, dtype=float) for p in parts])


def _fit_stage(
    model: _Model,
    measured: SpillStatistics,
    start: SimConfig,
    options: FitOptions,
    n_measured: int,
    log: Callable[[str], None],
) -> tuple[SimConfig, np.ndarray, np.ndarray, Any]:
    """One least-squares fit from ``start``: (fitted config, its parameter vector, the
    standard errors used, scipy's result)."""
    target = summary(measured, model.fit_spreads)
    errors = standard_errors(
        model.statistics(start),
        n_measured,
        model.sampler.xi.shape[0],
        model.fit_spreads,
        float(options.share_weight or 1.0),
        float(options.sdf_weight or 1.0),
    )

    def residuals(theta: np.ndarray) -> np.ndarray:
        return (summary(model.statistics(model.config(theta)), model.fit_spreads) - target) / errors

    lower, upper = model.bounds()
    theta0 = np.clip(model.vector(start), lower + 1e-9, upper - 1e-9)
    result = least_squares(
        residuals,
        theta0,
        bounds=(lower, upper),
        method="trf",
        diff_step=1e-2,
        x_scale=1.0,
        ftol=options.tolerance,
        xtol=options.tolerance,
        gtol=1e-8,
        max_nfev=options.max_evaluations,
    )
    log(f"  {result.nfev} evaluations, chi2 {2.0 * result.cost:.1f}: {result.message}")
    return model.config(result.x), result.x, errors, result


def _global_scale(model: _Model, start: SimConfig, measured_sdf: float) -> SimConfig:
    """``start`` with every line and the noise scaled by one factor so its median SDF is the
    measured one (bisection in log scale): a start the least-squares fit cannot miss."""

    def scaled(factor: float) -> SimConfig:
        return replace(
            start,
            ripple_tune=[a * factor for a in start.ripple_tune],
            noise_tune_rms=start.noise_tune_rms * factor,
        )

    lo, hi = math.log(0.05), math.log(20.0)
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        sdf = float(np.median(model.statistics(scaled(math.exp(mid))).sdf))
        lo, hi = (mid, hi) if sdf > measured_sdf else (lo, mid)
    return scaled(math.exp(0.5 * (lo + hi)))


def _base_start(base: SimConfig, harmonics_hz: tuple[float, ...], mains_hz: float) -> SimConfig:
    """The base preset's lines by harmonic number (its line at n x its own mains, taken as
    ``round(f / mains_hz)``, starts the candidate n x ``mains_hz``), a small line elsewhere:
    matched by number, not by frequency, so an off-nominal mains keeps the base's lines."""
    known = {round(f / mains_hz): a for f, a in zip(base.ripple_hz, base.ripple_tune)}
    small = min(base.ripple_tune) * 0.3 if base.ripple_tune else 3e-6
    tune = [known.get(round(f / mains_hz), small) for f in harmonics_hz]
    return replace(base, ripple_hz=list(harmonics_hz), ripple_tune=tune)


def _better_start(
    model: _Model,
    measured: SpillStatistics,
    starts: list[SimConfig],
    n_measured: int,
    options: FitOptions,
) -> SimConfig:
    """The start of lower chi^2 (the first one's standard errors for both): the lines from
    their measured power find lines the base preset does not have, the base preset's
    lines a start where one clipped spill's line powers mislead the linear response
    (measured: the reference Normal spill's 60 Hz line started 10 times too weak)."""
    target = summary(measured, False)
    simulated = [model.statistics(cfg) for cfg in starts]
    errors = standard_errors(
        simulated[0],
        n_measured,
        model.sampler.xi.shape[0],
        False,
        float(options.share_weight or 1.0),
        float(options.sdf_weight or 1.0),
    )
    chi2 = [float(np.sum(((summary(s, False) - target) / errors) ** 2)) for s in simulated]
    return starts[int(np.argmin(chi2))]


PROBE_TUNE = 1e-6
"""Amplitude of the probe lines that measure the spill's response to a line [unit tune]:
far below the ramp's velocity at every harmonic, so the response is linear."""


def _measured_start(model: _Model, measured: SpillStatistics, base: SimConfig) -> SimConfig:
    """Every candidate line started from the power measured at it, not from the base
    preset's value (whose lines need not sit at these harmonics): the simulated spill's
    response to a small line at each harmonic (one batch, no noise, through the monitor's
    sampling) converts the measured median line power, less the noise's expected share
    (4 times its floor band's periodogram level: a line's sine and cosine take the noise
    of the bins around it), into a tune amplitude."""
    probe = replace(
        model.base,
        ripple_tune=[PROBE_TUNE] * len(model.harmonics_hz),
        noise_tune_rms=0.0,
        monitor_noise=0.0,
    )
    model.evaluations += 1
    response = model.analyser.statistics(model.spills(probe, observed=False))
    gain = np.sqrt(np.median(response.line_power, axis=0)) / PROBE_TUNE
    floors = np.median(measured.floor_power, axis=0)
    noise = 4.0 * np.array([floors[model.analyser.floor_band(f)] for f in model.harmonics_hz])
    power = np.median(measured.line_power, axis=0)
    signal = np.maximum(power - noise, 0.01 * power)
    tune = np.clip(np.sqrt(signal) / np.maximum(gain, 1e-12), MIN_LINE_TUNE, 1e-3)
    return replace(base, ripple_hz=list(model.harmonics_hz), ripple_tune=[float(a) for a in tune])


@dataclass
class _Detection:
    """Stage 1's outcome at one set of candidate harmonics."""

    model: _Model
    measured: SpillStatistics
    fitted: SimConfig
    result: Any
    keep: list[float]
    dropped: list[float]

    def lines_only(self) -> SimConfig:
        """The fitted keys with the absent lines at 0."""
        tune = [
            a if f in self.keep else 0.0
            for f, a in zip(self.model.harmonics_hz, self.fitted.ripple_tune)
        ]
        return replace(self.fitted, ripple_tune=tune)


def _present_lines(
    model: _Model,
    measured: SpillStatistics,
    fitted: SimConfig,
    errors: np.ndarray,
    line_chi2: float,
) -> tuple[list[float], list[float]]:
    """(present, absent) candidate harmonics [Hz]: a line is absent when setting it to 0
    in ``fitted`` raises chi^2 by less than ``line_chi2``; the strongest is kept at least (a
    spill without any line is no ripple model)."""
    target = summary(measured, False)

    def chi2(cfg: SimConfig) -> float:
        return float(np.sum(((summary(model.statistics(cfg), False) - target) / errors) ** 2))

    chi2_all = chi2(fitted)
    keep: list[float] = []
    dropped: list[float] = []
    for k, f in enumerate(model.harmonics_hz):
        without = list(fitted.ripple_tune)
        without[k] = 0.0
        cost = chi2(replace(fitted, ripple_tune=without)) - chi2_all
        (keep if cost >= line_chi2 else dropped).append(f)
    if not keep:
        keep = [model.harmonics_hz[int(np.argmax(fitted.ripple_tune))]]
        dropped = [f for f in model.harmonics_hz if f not in keep]
    return keep, dropped


def _hz(frequencies: list[float]) -> str:
    return ", ".join(f"{f:g}" for f in frequencies)


def _harmonics(mains_hz: float, max_harmonic: int, step_ms: float) -> tuple[float, ...]:
    """Candidate lines: the harmonics 1 .. ``max_harmonic`` of ``mains_hz`` [Hz] below the
    loop's Nyquist frequency (control step ``step_ms`` [ms])."""
    nyquist = 0.5e3 / step_ms
    return tuple(
        round(mains_hz * n, 4) for n in range(1, max_harmonic + 1) if mains_hz * n < nyquist
    )


def _find_mains(
    spills: np.ndarray,
    model: _Model,
    fitted: SimConfig,
    options: FitOptions,
    sampling: Sampling | None,
) -> MainsEstimate:
    """The mains frequency of the measured ``spills``: the peak of their harmonics' power
    (``spectrum.search_mains``) less the peak's offset on spills the model simulates at the
    nominal frequency (``model`` at its harmonics, under the keys ``fitted``), as the monitor
    records them; only harmonics below the monitor's Nyquist frequency take part."""
    cfg = model.base
    nyquist = 0.5e3 / (cfg.step_ms if sampling is None else sampling.interval_ms)
    search = (cfg.step_ms, cfg.fill_bins, options.mains_hz, options.max_harmonic)
    data = search_mains(spills, *search, options.mains_search, nyquist)
    # the offset from the stage-2 batch: 64 spills leave it uncertain by half its size
    batch = _Model(
        cfg, model.harmonics_hz, False, options.sim_spills, model.on_evaluation, model.observation
    )
    simulated = search_mains(batch.spills(fitted), *search, options.mains_search, nyquist)
    model.evaluations += 1
    span_ms = (cfg.n_steps - cfg.fill_bins) * cfg.step_ms
    return mains_estimate(data, simulated, options.mains_hz, options.max_harmonic, span_ms)


def calibrate(
    spills: np.ndarray,
    base: SimConfig,
    options: FitOptions = FitOptions(),
    log: Callable[[str], None] = print,
    on_evaluation: Callable[[], None] | None = None,
    sampling: Sampling | None = None,
) -> CalibrationFit:
    """Fit the disturbance keys of ``base`` to measured unregulated spills.

    Args:
        spills: spill rate per control step of N spills, shape (N, base.n_steps) [any scale].
        sampling: the monitor's sampling where it is coarser than the control step
            (``MeasuredSpill.sampling``): the simulated spills are sampled alike.
        base: the preset every key not fitted is taken from (its ``n_steps``, ``step_ms``
            and ``fill_bins`` must be the spills').
        options: see ``FitOptions``.
        log: where the stages' lines go.
        on_evaluation: called after each simulation of the model's batch (a progress bar).
    """
    started = time.perf_counter()
    spills = np.atleast_2d(np.asarray(spills, dtype=float))
    n_measured = spills.shape[0]
    observation = None if sampling is None else sampling.matrix(base.n_steps, base.step_ms)
    fixed = dict(FIXED_REASONS)
    fit_spreads = n_measured >= options.min_spills_for_spread and not options.one_setting
    if options.one_setting:
        if n_measured < 3:
            raise ValueError("one_setting needs at least 3 spills")
        reason = "the spills are of one setting: a spread between settings needs spills of several"
        fixed["ripple_line_sigma"] = reason
        fixed["ripple_overall_sigma"] = reason
        for key in JITTER_KEYS:
            fixed.pop(key)
    elif not fit_spreads:
        reason = (
            f"{n_measured} spill(s): a spread between settings needs at least "
            f"{options.min_spills_for_spread}"
        )
        fixed["ripple_line_sigma"] = reason
        fixed["ripple_overall_sigma"] = reason
    weight = 1.0 if n_measured >= options.min_spills_for_spread else FEW_SPILLS_WEIGHT
    options = replace(
        options,
        share_weight=weight if options.share_weight is None else options.share_weight,
        sdf_weight=weight if options.sdf_weight is None else options.sdf_weight,
    )
    history: list[str] = []

    def note(line: str) -> None:
        history.append(line)
        log(line)

    def stage1(mains_hz: float) -> _Detection:
        """Stage 1 at the harmonics of ``mains_hz`` [Hz]: every candidate, the spreads at
        the base preset's values, from the lines' measured power; then which are present."""
        harmonics = _harmonics(mains_hz, options.max_harmonic, base.step_ms)
        model = _Model(base, harmonics, False, options.detection_spills, on_evaluation, observation)
        measured = model.analyser.statistics(spills)
        sdf = float(np.median(measured.sdf))
        starts = [
            _global_scale(model, _measured_start(model, measured, base), sdf),
            _global_scale(model, _base_start(base, model.harmonics_hz, mains_hz), sdf),
        ]
        start = _better_start(model, measured, starts, n_measured, options)
        note(f"calibrate: stage 1, {len(harmonics)} candidate harmonics, {n_measured} spill(s)")
        fitted, _, errors, result = _fit_stage(model, measured, start, options, n_measured, note)
        keep, dropped = _present_lines(model, measured, fitted, errors, options.line_chi2)
        note(f"  lines kept {_hz(keep)} Hz; absent {_hz(dropped) or 'none'}")
        return _Detection(model, measured, fitted, result, keep, dropped)

    # The mains frequency: the spills' harmonics' power peaks off the mains where the flux
    # clips, so the same search on the model's spills (stage 1's present lines, at the
    # nominal frequency) gives the offset to remove; stage 1 again at the found harmonics.
    detection = stage1(options.mains_hz)
    evaluations = detection.model.evaluations
    mains = not_searched(options.mains_hz)
    if options.mains_search > 0.0:
        present = detection.lines_only()
        mains = _find_mains(spills, detection.model, present, options, sampling)
        note(mains.describe())
        if mains.used_hz != options.mains_hz:
            detection = stage1(mains.used_hz)
            evaluations += detection.model.evaluations
    model, measured, stage1_fit = detection.model, detection.measured, detection.fitted
    result1, keep, dropped = detection.result, detection.keep, detection.dropped
    harmonics = model.harmonics_hz

    # Stage 2: the present lines, with the spreads where the spills allow.
    kept_tune = [a for f, a in zip(harmonics, stage1_fit.ripple_tune) if f in keep]
    jitter: dict[str, tuple[float, float]] = {}
    if options.one_setting:  # direct estimates from the present lines, kept through stage 2
        kept = [harmonics.index(f) for f in keep]
        lines_only = replace(
            measured,
            line_power=measured.line_power[:, kept],
            line_phase=measured.line_phase[:, kept],
        )
        raw = jitter_estimates(lines_only, tuple(keep))
        jitter = debiased_jitter(
            replace(stage1_fit, ripple_hz=list(keep), ripple_tune=kept_tune),
            raw,
            n_measured,
            model.analyser,
            [harmonics.index(f) for f in keep],
            model.observed,
        )
        stage1_fit = replace(stage1_fit, **jitter_values(jitter))
        base = replace(base, **jitter_values(jitter))
        note(
            "  jitter of one setting: "
            + ", ".join(f"{key} {v:.3g} +- {e:.2g}" for key, (v, e) in jitter.items())
        )
    model2 = _Model(base, tuple(keep), fit_spreads, options.sim_spills, on_evaluation, observation)
    start2 = replace(stage1_fit, ripple_hz=list(keep), ripple_tune=kept_tune)
    measured2 = model2.analyser.statistics(spills)
    note("calibrate: stage 2, the present lines" + (" and the spreads" if fit_spreads else ""))
    fitted, theta, errors, result = _fit_stage(model2, measured2, start2, options, n_measured, note)
    evaluations += model2.evaluations
    simulated_rate = model2.spills(fitted)
    fitted_stats = model2.analyser.statistics(simulated_rate)
    as_they_are = SpectrumAnalyser(base.n_steps, base.step_ms, base.fill_bins, tuple(keep))
    drift = drift_check(
        as_they_are.statistics(spills), as_they_are.statistics(simulated_rate), min(keep)
    )
    note(drift.describe())
    names = summary_names(model2.analyser, fit_spreads)
    target = summary(measured2, fit_spreads)
    simulated = summary(fitted_stats, fit_spreads)
    residuals = [
        Residual(n, float(m), float(s), float(e))
        for n, m, s, e in zip(names, target, simulated, errors)
    ]
    chi2 = float(np.sum(((simulated - target) / errors) ** 2))
    dof = max(len(target) - len(theta), 1)
    keys = _fitted_keys(model2, fitted, theta, result, fixed)
    units = {"episode_amplitude_jitter": "relative", "episode_phase_jitter": "rad"}
    estimated = [
        FittedKey(key, value, error, units.get(key, "ms"), "")
        for key, (value, error) in jitter.items()
    ]
    keys = [k for k in keys if not k.note] + estimated + [k for k in keys if k.note]
    converged = bool(result1.status > 0 and result.status > 0)
    message = (
        result.message
        if converged
        else (result1.message if result1.status <= 0 else result.message)
    )
    return CalibrationFit(
        sim=fitted,
        keys=keys,
        residuals=residuals,
        chi2=chi2,
        dof=dof,
        converged=converged,
        message=str(message),
        n_spills=n_measured,
        lines_dropped=dropped,
        fixed=fixed,
        seconds=time.perf_counter() - started,
        evaluations=evaluations,
        measured=measured2,
        fitted_statistics=fitted_stats,
        analyser=model2.analyser,
        measured_rate=spills,
        simulated_rate=simulated_rate,
        history=history,
        mains=mains,
        sampling=sampling,
        drift=drift,
    )


def model_lines(fit: CalibrationFit) -> list[str]:
    """What the fit found of the measurement itself, one line each (the command prints them,
    the preset's header holds them): the mains frequency, the monitor's sampling, the drift."""
    lines = [] if fit.mains is None else [fit.mains.describe()]
    if fit.sampling is not None:
        lines.append(f"sampling: {fit.sampling.describe()}; the simulated spills sampled alike")
    return lines + ([] if fit.drift is None else [fit.drift.describe()])


def _fitted_keys(
    model: _Model, fitted: SimConfig, theta: np.ndarray, result: Any, fixed: dict[str, str]
) -> list[FittedKey]:
    """Every fitted key with its 1-sigma uncertainty from the Jacobian at the solution
    (cov = (J^T J)^-1 of the whitened residuals; a parameter at a bound gets none)."""
    jacobian = np.asarray(result.jac)
    active = np.asarray(result.active_mask)
    free = active == 0
    sigma = np.full(theta.size, np.nan)
    if free.any():
        sub = jacobian[:, free]
        cov = np.linalg.pinv(sub.T @ sub)
        sigma[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    k = len(model.harmonics_hz)
    keys = []
    for i, (f, a) in enumerate(zip(model.harmonics_hz, fitted.ripple_tune)):
        keys.append(FittedKey(f"ripple_tune[{f:g} Hz]", a, _log_error(a, sigma[i]), "unit tune"))
    keys.append(
        FittedKey(
            "noise_tune_rms",
            fitted.noise_tune_rms,
            _log_error(fitted.noise_tune_rms, sigma[k]),
            "unit tune",
        )
    )
    keys.append(
        FittedKey(
            "noise_tau_ms", fitted.noise_tau_ms, _log_error(fitted.noise_tau_ms, sigma[k + 1]), "ms"
        )
    )
    keys.append(
        FittedKey(
            "monitor_noise",
            fitted.monitor_noise,
            _log_error(fitted.monitor_noise, sigma[k + 2]),
            "nominal rate",
        )
    )
    if model.fit_spreads:
        keys.append(
            FittedKey(
                "ripple_line_sigma", fitted.ripple_line_sigma, _plain(sigma[k + 3]), "ln units"
            )
        )
        keys.append(
            FittedKey(
                "ripple_overall_sigma",
                fitted.ripple_overall_sigma,
                _plain(sigma[k + 4]),
                "ln units",
            )
        )
    for key, reason in fixed.items():
        keys.append(FittedKey(key, float(getattr(fitted, key)), None, "", f"fixed: {reason}"))
    return keys


def _log_error(value: float, log_sigma: float) -> float | None:
    return None if not np.isfinite(log_sigma) else float(value * log_sigma)


def _plain(sigma: float) -> float | None:
    return None if not np.isfinite(sigma) else float(sigma)
