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

from mu2e_ablate.calibration.forward import SpillSampler
from mu2e_ablate.calibration.spectrum import SpectrumAnalyser, SpillStatistics, band_names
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
FIT_SETTING_SEED = 1_000_000
"""First setting seed of the fit's simulated spills: far from the seeds a study uses."""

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
    """Mains frequency [Hz]: the candidate lines are its harmonics."""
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

    def residual(self, name: str) -> Residual:
        return next(r for r in self.residuals if r.name == name)


class _Model:
    """Statistics of the simulated spills as a function of a parameter vector."""

    def __init__(
        self,
        base: SimConfig,
        harmonics_hz: tuple[float, ...],
        fit_spreads: bool,
        sim_spills: int,
        on_evaluation: Callable[[], None] | None = None,
    ) -> None:
        self.on_evaluation = on_evaluation
        self.base = replace(
            base, ripple_hz=list(harmonics_hz), ripple_tune=[0.0] * len(harmonics_hz)
        )
        self.harmonics_hz = harmonics_hz
        self.fit_spreads = fit_spreads
        episodes = [Episode(FIT_SETTING_SEED + i, Purpose.TUNE, 0) for i in range(sim_spills)]
        self.sampler = SpillSampler(self.base, episodes, moment_matched=True)
        self.analyser = SpectrumAnalyser(base.n_steps, base.step_ms, base.fill_bins, harmonics_hz)
        self.evaluations = 0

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
        return self.analyser.statistics(self.sampler.spills(cfg))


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


JITTER_KEYS = ("episode_amplitude_jitter", "episode_phase_jitter", "episode_timing_jitter_ms")


def jitter_estimates(
    stats: SpillStatistics, harmonics_hz: tuple[float, ...], resamples: int = 200
) -> dict[str, tuple[float, float]]:
    """Spill-to-spill jitter of spills of one setting, key -> (value, bootstrap 1-sigma).

    Direct estimates from the lines' amplitudes and phases across the spills, not matched
    through the simulator: a line's phase varies by the per-line jitter and by the common
    timing jitter times 2 pi f, so each line's circular variance -ln(R^2) (R the mean
    resultant length, R^2 debiased for N spills) is fitted by sigma_phase^2 + (2 pi f tau)^2,
    the lines weighted by their amplitude; the amplitude jitter is the relative spread of the
    strongest line (the weaker ones carry more of the noise and of the other lines' harmonics).
    """
    amplitude = np.sqrt(stats.line_power)
    f_per_ms = np.asarray(harmonics_hz) * 1e-3

    def estimate(rows: np.ndarray) -> np.ndarray:
        n = rows.size
        phases, amps = stats.line_phase[rows], amplitude[rows]
        resultant = np.abs(np.exp(1j * phases).mean(axis=0))
        r2 = np.clip((n * resultant**2 - 1.0) / (n - 1.0), 1e-6, 1.0)
        weights = amps.mean(axis=0)
        design = np.stack([np.ones_like(f_per_ms), (2.0 * np.pi * f_per_ms) ** 2], axis=1)
        if f_per_ms.size >= 2:
            solution = np.linalg.lstsq(
                design * weights[:, None], -np.log(r2) * weights, rcond=None
            )[0]
        else:
            solution = np.array([-np.log(r2[0]), 0.0])
        strongest = int(np.argmax(weights))
        spread = amps[:, strongest].std(ddof=1) / amps[:, strongest].mean()
        return np.array(
            [spread, math.sqrt(max(solution[0], 0.0)), math.sqrt(max(solution[1], 0.0))]
        )

    n_spills = stats.line_phase.shape[0]
    value = estimate(np.arange(n_spills))
    rng = np.random.default_rng(0)
    draws = np.stack(
        [
            estimate(np.asarray(rng.integers(0, n_spills, n_spills)))
            for _ in range(max(resamples, 1))
        ]
    )
    error = draws.std(axis=0) if resamples > 1 else np.full(value.shape, np.nan)
    return {key: (float(v), float(e)) for key, v, e in zip(JITTER_KEYS, value, error)}


def _values(estimates: dict[str, tuple[float, float]]) -> dict[str, Any]:
    """key -> value of key -> (value, error), for ``dataclasses.replace``."""
    return {key: value for key, (value, _) in estimates.items()}


JITTER_SETTINGS = 8
"""Settings simulated to debias the jitter estimates (each as many spills as measured)."""


def _debiased_jitter(
    cfg: SimConfig,
    raw: dict[str, tuple[float, float]],
    n_spills: int,
    analyser: SpectrumAnalyser,
    kept: list[int],
) -> dict[str, tuple[float, float]]:
    """The raw estimates corrected by the simulator: spills of ``JITTER_SETTINGS`` settings
    of ``cfg`` with the raw jitter, ``n_spills`` each, estimated as the data were; each key
    scaled by (jitter simulated) / (its mean estimate): the noise and the other lines' phases
    add scatter that the direct estimate takes for jitter (measured: +30 % in phase)."""
    from mu2e_ablate.calibration.forward import unregulated_spills

    simulated = replace(cfg, **_values(raw))
    estimates = []
    for s in range(JITTER_SETTINGS):
        episodes = [
            Episode(FIT_SETTING_SEED + 7919 * (s + 1), Purpose.TUNE, i) for i in range(n_spills)
        ]
        stats = analyser.statistics(unregulated_spills(simulated, episodes))
        lines_only = replace(
            stats, line_power=stats.line_power[:, kept], line_phase=stats.line_phase[:, kept]
        )
        estimates.append(jitter_estimates(lines_only, tuple(cfg.ripple_hz), resamples=0))
    out = {}
    for key, (value, error) in raw.items():
        mean = float(np.mean([e[key][0] for e in estimates]))
        scale = value / mean if mean > 0 else 1.0
        out[key] = (value * scale, error * scale)
    return out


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


def _start(base: SimConfig, harmonics_hz: tuple[float, ...]) -> SimConfig:
    """The base preset's lines where a candidate harmonic is one of them, a small line else."""
    known = dict(zip(base.ripple_hz, base.ripple_tune))
    tune = [
        known.get(f, min(base.ripple_tune) * 0.3 if base.ripple_tune else 3e-6)
        for f in harmonics_hz
    ]
    return replace(base, ripple_hz=list(harmonics_hz), ripple_tune=tune)


def calibrate(
    spills: np.ndarray,
    base: SimConfig,
    options: FitOptions = FitOptions(),
    log: Callable[[str], None] = print,
    on_evaluation: Callable[[], None] | None = None,
) -> CalibrationFit:
    """Fit the disturbance keys of ``base`` to measured unregulated spills.

    Args:
        spills: spill rate per control step of N spills, shape (N, base.n_steps) [any scale].
        base: the preset every key not fitted is taken from (its ``n_steps``, ``step_ms``
            and ``fill_bins`` must be the spills').
        options: see ``FitOptions``.
        log: where the stages' lines go.
        on_evaluation: called after each simulation of the model's batch (a progress bar).
    """
    started = time.perf_counter()
    spills = np.atleast_2d(np.asarray(spills, dtype=float))
    n_measured = spills.shape[0]
    harmonics = tuple(options.mains_hz * n for n in range(1, options.max_harmonic + 1))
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

    # Stage 1: every candidate harmonic, the spreads at the base preset's values.
    model = _Model(base, harmonics, False, options.detection_spills, on_evaluation)
    measured = model.analyser.statistics(spills)
    start = _global_scale(model, _start(base, harmonics), float(np.median(measured.sdf)))
    note(f"calibrate: stage 1, {len(harmonics)} candidate harmonics, {n_measured} spill(s)")
    stage1, theta1, errors1, result1 = _fit_stage(model, measured, start, options, n_measured, note)
    target1 = summary(measured, False)
    chi2_all = float(np.sum(((summary(model.statistics(stage1), False) - target1) / errors1) ** 2))
    keep: list[float] = []
    dropped: list[float] = []
    for k, f in enumerate(harmonics):
        without = list(stage1.ripple_tune)
        without[k] = 0.0
        chi2 = float(
            np.sum(
                (
                    (
                        summary(model.statistics(replace(stage1, ripple_tune=without)), False)
                        - target1
                    )
                    / errors1
                )
                ** 2
            )
        )
        (keep if chi2 - chi2_all >= options.line_chi2 else dropped).append(f)
    if not keep:  # at least the strongest line: a spill without any line is no ripple model
        keep = [harmonics[int(np.argmax(stage1.ripple_tune))]]
        dropped = [f for f in harmonics if f not in keep]
    note(
        f"  lines kept {', '.join(f'{f:g}' for f in keep)} Hz; absent {', '.join(f'{f:g}' for f in dropped) or 'none'}"
    )
    evaluations = model.evaluations

    # Stage 2: the present lines, with the spreads where the spills allow.
    kept_tune = [a for f, a in zip(harmonics, stage1.ripple_tune) if f in keep]
    jitter: dict[str, tuple[float, float]] = {}
    if options.one_setting:  # direct estimates from the present lines, kept through stage 2
        kept = [harmonics.index(f) for f in keep]
        lines_only = SpillStatistics(
            sdf=measured.sdf,
            shares=measured.shares,
            line_power=measured.line_power[:, kept],
            line_phase=measured.line_phase[:, kept],
            floor_power=measured.floor_power,
            envelope_slope=measured.envelope_slope,
        )
        raw = jitter_estimates(lines_only, tuple(keep))
        jitter = _debiased_jitter(
            replace(stage1, ripple_hz=list(keep), ripple_tune=kept_tune),
            raw,
            n_measured,
            model.analyser,
            [harmonics.index(f) for f in keep],
        )
        stage1 = replace(stage1, **_values(jitter))
        base = replace(base, **_values(jitter))
        note(
            "  jitter of one setting: "
            + ", ".join(f"{key} {v:.3g} +- {e:.2g}" for key, (v, e) in jitter.items())
        )
    model2 = _Model(base, tuple(keep), fit_spreads, options.sim_spills, on_evaluation)
    start2 = replace(stage1, ripple_hz=list(keep), ripple_tune=kept_tune)
    measured2 = model2.analyser.statistics(spills)
    note("calibrate: stage 2, the present lines" + (" and the spreads" if fit_spreads else ""))
    fitted, theta, errors, result = _fit_stage(model2, measured2, start2, options, n_measured, note)
    evaluations += model2.evaluations
    simulated_rate = model2.sampler.spills(fitted)
    fitted_stats = model2.analyser.statistics(simulated_rate)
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
    )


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
