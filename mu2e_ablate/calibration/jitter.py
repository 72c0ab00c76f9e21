"""The spill-to-spill jitter of one setting, estimated directly from the lines' amplitudes and
phases across its spills (``--one-setting``), not matched through the simulator, and the
estimator's bias removed by simulating the estimated machine (``debiased_jitter``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from mu2e_ablate.calibration.forward import FIT_SETTING_SEED
from mu2e_ablate.calibration.spectrum import SpectrumAnalyser, SpillStatistics
from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.disturbance import Episode
from mu2e_ablate.sim.seeding import Purpose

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


def jitter_values(estimates: dict[str, tuple[float, float]]) -> dict[str, Any]:
    """key -> value of key -> (value, error), for ``dataclasses.replace``."""
    return {key: value for key, (value, _) in estimates.items()}


JITTER_SETTINGS = 8
"""Settings simulated to debias the jitter estimates (each as many spills as measured)."""


def debiased_jitter(
    cfg: SimConfig,
    raw: dict[str, tuple[float, float]],
    n_spills: int,
    analyser: SpectrumAnalyser,
    kept: list[int],
    observed: Callable[[np.ndarray], np.ndarray],
) -> dict[str, tuple[float, float]]:
    """The raw estimates corrected by the simulator: spills of ``JITTER_SETTINGS`` settings
    of ``cfg`` with the raw jitter, ``n_spills`` each, estimated as the data were; each key
    scaled by (jitter simulated) / (its mean estimate): the noise and the other lines' phases
    add scatter that the direct estimate takes for jitter (measured: +30 % in phase)."""
    from mu2e_ablate.calibration.forward import unregulated_spills

    simulated = replace(cfg, **jitter_values(raw))
    estimates = []
    for s in range(JITTER_SETTINGS):
        episodes = [
            Episode(FIT_SETTING_SEED + 7919 * (s + 1), Purpose.TUNE, i) for i in range(n_spills)
        ]
        stats = analyser.statistics(observed(unregulated_spills(simulated, episodes)))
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
