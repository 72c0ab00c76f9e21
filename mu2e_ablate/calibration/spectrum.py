"""The statistics of a set of spills that the calibration matches, measured or simulated.

Each spill (a rate per control step) is cut after its ``fill_bins`` and normalised to mean 1,
as the SDF is. Per spill:

- ``sdf``: 1 / (1 + var x), the project's metric (``task.metrics``);
- ``shares``: its variance by band (< 100 Hz, 100-200, 200-500, 500-1000, > 1 kHz), from
  ``task.metrics.band_variance_shares``;
- ``line_power``: the squared amplitude of x at each candidate mains harmonic, from one
  least-squares fit of x by a quadratic envelope plus a sine and a cosine at every harmonic.
  The spill is 43 ms long, so 60 Hz harmonics are 2.6 periodogram bins apart and leak into
  each other; the joint fit separates them where a periodogram would not;
- ``floor_power``: the mean periodogram of what that fit leaves (noise, and lines off the
  harmonics) in octave bands between 25 Hz and the Nyquist frequency: the coloured noise's
  rms sets its level, its correlation time its shape (the spill follows the tune's velocity,
  so its noise spectrum rises as f^2 up to 1 / (2 pi tau) and falls beyond), and the
  monitor noise adds a white floor that shows in the top bands.

The fit compares means over spills of ``log(line_power + LINE_POWER_FLOOR)`` and
``log(floor_power)``: log-normal spreads make logs the quantities whose means are the
medians' logs.

The fit's analyser is made with ``detrend``: its SDF and shares are then of x less the
joint fit's envelope (a quadratic trend per spill), the same for measured and simulated
spills, so a slow drift of the measured rate, which no key of ``sim`` makes, does not move
the keys; ``slow_power`` (the power below the lowest candidate harmonic, lines removed,
trend kept) tells how much of it there was. ``find_mains`` finds the mains frequency from
the spills themselves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mu2e_ablate.calibration.forward import matmul

BAND_EDGES_HZ = (100.0, 200.0, 500.0, 1000.0)
"""Edges of the variance-share bands [Hz] (the presets' and the reference spills')."""
FLOOR_EDGES_HZ = (25.0, 100.0, 200.0, 400.0, 800.0, 1600.0, 3200.0)
"""Lower edges of the noise-floor bands [Hz]; the last band runs to the Nyquist frequency."""
LINE_POWER_FLOOR = 1e-6
"""Added to a line's squared amplitude before its log [nominal rate^2]: a line of
amplitude 0.001 of the nominal rate, far below any noise floor, keeps log finite."""


def band_names(edges_hz: tuple[float, ...] = BAND_EDGES_HZ) -> list[str]:
    """'0-100 Hz', ..., '>1000 Hz'."""
    bounds = (0.0, *edges_hz)
    return [f"{lo:g}-{hi:g} Hz" for lo, hi in zip(bounds[:-1], bounds[1:])] + [
        f">{edges_hz[-1]:g} Hz"
    ]


def normalised(rate: np.ndarray, fill_bins: int) -> np.ndarray:
    """Spills cut after ``fill_bins`` and divided by their mean, shape (N, n - fill_bins)."""
    x = np.asarray(rate, dtype=np.float64)[:, fill_bins:]
    return x / x.mean(axis=1, keepdims=True)


@dataclass
class SpillStatistics:
    """Per-spill statistics of N spills (see the module docstring); arrays of leading size N."""

    sdf: np.ndarray
    shares: np.ndarray
    line_power: np.ndarray
    line_phase: np.ndarray
    """Phase of x at each candidate harmonic, x ~ A sin(2 pi f t + phase) [rad]."""
    floor_power: np.ndarray
    envelope_slope: np.ndarray
    """Relative change of the fitted envelope over the spill (its linear term times the
    spill length): 0 for the flat spill a linear ramp gives."""
    slow_power: np.ndarray
    """Variance of x below the lowest candidate harmonic, the lines removed: the fitted
    envelope's and the residual's below that frequency [nominal rate^2, relative]."""

    @property
    def log_line_power(self) -> np.ndarray:
        return np.log(self.line_power + LINE_POWER_FLOOR)

    @property
    def log_floor_power(self) -> np.ndarray:
        return np.log(self.floor_power)


class SpectrumAnalyser:
    """The statistics of spills of one length and step, at fixed candidate harmonics."""

    def __init__(
        self,
        n_bins: int,
        step_ms: float,
        fill_bins: int,
        harmonics_hz: tuple[float, ...],
        detrend: bool = False,
    ) -> None:
        self.n_bins, self.step_ms, self.fill_bins = n_bins, step_ms, fill_bins
        self.detrend = detrend
        self.harmonics_hz = tuple(harmonics_hz)
        m = n_bins - fill_bins
        t_s = (np.arange(m) + 0.5) * step_ms * 1e-3
        u = 2.0 * t_s / t_s[-1] - 1.0  # the envelope on [-1, 1], well conditioned
        columns = [np.ones(m), u, u * u]
        for f in self.harmonics_hz:
            columns += [np.sin(2.0 * np.pi * f * t_s), np.cos(2.0 * np.pi * f * t_s)]
        self.design = np.stack(columns, axis=1)
        self.design_t = np.ascontiguousarray(self.design.T)
        self.pseudo_inverse_t = np.ascontiguousarray(np.linalg.pinv(self.design).T)
        self.freqs_hz = np.fft.rfftfreq(m, d=step_ms * 1e-3)
        edges = (*FLOOR_EDGES_HZ, self.freqs_hz[-1] + 1.0)
        self.floor_masks = [
            (self.freqs_hz >= lo) & (self.freqs_hz < hi) for lo, hi in zip(edges[:-1], edges[1:])
        ]
        self.floor_masks = [mask for mask in self.floor_masks if mask.any()]
        lowest = min(self.harmonics_hz, default=np.inf)
        self.slow_mask = (self.freqs_hz > 0.0) & (self.freqs_hz < lowest)
        # Band sums as one matrix product: (frequencies, bands) of 0/1, and of 1/count.
        self.floor_matrix = np.stack([mask / mask.sum() for mask in self.floor_masks], axis=1)
        share_bounds = (0.0, *BAND_EDGES_HZ, np.inf)
        self.share_matrix = np.stack(
            [
                ((self.freqs_hz >= lo) & (self.freqs_hz < hi)).astype(float)
                for lo, hi in zip(share_bounds[:-1], share_bounds[1:])
            ],
            axis=1,
        )

    def floor_band(self, f_hz: float) -> int:
        """The index of the noise-floor band holding ``f_hz`` [Hz] (the nearest one)."""
        centres = [float(np.mean(self.freqs_hz[mask])) for mask in self.floor_masks]
        inside = [
            i
            for i, mask in enumerate(self.floor_masks)
            if self.freqs_hz[mask][0] <= f_hz <= self.freqs_hz[mask][-1]
        ]
        return inside[0] if inside else int(np.argmin(np.abs(np.asarray(centres) - f_hz)))

    def floor_band_names(self) -> list[str]:
        names = []
        for mask in self.floor_masks:
            f = self.freqs_hz[mask]
            names.append(f"{f[0]:.0f}-{f[-1]:.0f} Hz")
        return names

    def fit_lines(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(coefficients (N, 3 + 2K) of the joint fit, residual (N, m)) of normalised spills."""
        coefficients = matmul(x, self.pseudo_inverse_t)
        return coefficients, x - matmul(coefficients, self.design_t)

    def periodogram(self, x: np.ndarray) -> np.ndarray:
        """Power per frequency of x - mean [nominal rate^2 per bin], shape (N, len(freqs_hz))."""
        centred = x - x.mean(axis=1, keepdims=True)
        return np.abs(np.fft.rfft(centred, axis=1)) ** 2 / centred.shape[1] ** 2

    def statistics(self, rate: np.ndarray) -> SpillStatistics:
        """The statistics of spills ``rate`` (N, n_bins) [any positive scale]."""
        rate = np.atleast_2d(rate)
        if rate.shape[1] != self.n_bins:
            raise ValueError(f"spills of {rate.shape[1]} bins, the analyser's have {self.n_bins}")
        x = normalised(rate, self.fill_bins)
        coefficients, residual = self.fit_lines(x)
        sines, cosines = coefficients[:, 3::2], coefficients[:, 4::2]
        trend = matmul(coefficients[:, 1:3], self.design_t[1:3])
        kept = x - trend if self.detrend else x
        # The shares as task.metrics.band_variance_shares computes them (a test holds the two
        # together), from the one periodogram of x (less its trend with ``detrend``).
        band_power = self.periodogram(kept) @ self.share_matrix
        residual_power = self.periodogram(residual)
        return SpillStatistics(
            sdf=1.0 / (1.0 + kept.var(axis=1)),
            shares=band_power / band_power.sum(axis=1, keepdims=True),
            line_power=sines**2 + cosines**2,
            line_phase=np.arctan2(cosines, sines),
            floor_power=residual_power @ self.floor_matrix,
            envelope_slope=2.0 * coefficients[:, 1],
            slow_power=trend.var(axis=1) + 2.0 * residual_power[:, self.slow_mask].sum(axis=1),
        )


MAINS_SEARCH = 0.02
"""Half-width of the mains search, relative to the nominal frequency (+-2 %: 58.8 to 61.2
Hz at 60 Hz; a grid's mains stays within a fraction of a percent of its nominal value)."""
MAINS_GRID = 121
"""Frequencies of the search's grid (0.02 Hz apart at 60 Hz), refined by a parabola."""
MAINS_PHASE_RAD = 0.1
"""Phase drift over the spill at the highest candidate harmonic below which the nominal
frequency is kept: the sines of the two frequencies then differ by less than 0.5 % of
their power at every harmonic, and the fit cannot tell them apart."""
MAINS_SIGMAS = 3.0
"""The found frequency replaces the nominal one only this many standard errors away."""


@dataclass(frozen=True)
class MainsSearch:
    """Where the spills' power at the harmonics peaks (``search_mains``)."""

    peak_hz: float
    sigma_hz: float
    """1-sigma of ``peak_hz``: its spread over the spills resampled with replacement (from 3
    spills on), else from the curvature of the explained power (white residual)."""
    search: tuple[float, float]
    """The frequencies searched [Hz]."""
    harmonics: int
    """The harmonics that took part."""


@dataclass(frozen=True)
class MainsEstimate:
    """The mains frequency found from the spills: the peak of their power at the harmonics
    less the model's own offset (``bias_hz``: the same search on spills the model simulates
    at the nominal frequency; the running maximum clips the flux in part of every ripple
    period, more as the ramp slows, so the spill's fundamental drifts in phase along the
    spill and its power peaks off the mains: +0.14 Hz for the mu2e preset)."""

    nominal_hz: float
    found_hz: float
    uncertainty_hz: float
    """1-sigma of ``found_hz`` (the measured peak's and the model's offset's together)."""
    used_hz: float
    """What the fit uses: ``found_hz`` where it differs from the nominal frequency by more
    than ``MAINS_SIGMAS`` standard errors and than the fit can resolve, else the nominal."""
    bias_hz: float
    search: tuple[float, float]
    harmonics: int

    @property
    def at_edge(self) -> bool:
        """The peak sits at an end of the search (the mains may lie beyond it)."""
        step = (self.search[1] - self.search[0]) / (MAINS_GRID - 1)
        return min(abs(self.found_hz + self.bias_hz - f) for f in self.search) < 0.5 * step

    def describe(self) -> str:
        if self.harmonics == 0:
            return f"mains: {self.nominal_hz:g} Hz as given (not searched)"
        verdict = (
            f"the lines at its harmonics (nominal {self.nominal_hz:g} Hz)"
            if self.used_hz != self.nominal_hz
            else f"consistent with the nominal {self.nominal_hz:g} Hz, which the lines keep"
        )
        return (
            f"mains: {self.found_hz:.3f} +- {self.uncertainty_hz:.3f} Hz found from the spills' "
            f"power at {self.harmonics} harmonics ({self.search[0]:.2f}-{self.search[1]:.2f} Hz "
            f"searched, the model's offset {self.bias_hz:+.3f} Hz removed)"
            f"{' AT THE EDGE of the search' if self.at_edge else ''}: {verdict}"
        )


def not_searched(nominal_hz: float) -> MainsEstimate:
    """The estimate of a fit told the mains frequency (no search)."""
    return MainsEstimate(nominal_hz, nominal_hz, 0.0, nominal_hz, 0.0, (nominal_hz,) * 2, 0)


def harmonic_power(x: np.ndarray, step_ms: float, harmonics_hz: np.ndarray) -> np.ndarray:
    """Per spill, the power of normalised spills ``x`` (N, m) that a least-squares fit by a
    quadratic envelope plus a sine and a cosine at each of ``harmonics_hz`` [Hz] explains,
    shape (N,) [relative rate^2 x samples]."""
    m = x.shape[1]
    t_s = (np.arange(m) + 0.5) * step_ms * 1e-3
    u = 2.0 * t_s / t_s[-1] - 1.0
    phase = 2.0 * np.pi * t_s[:, None] * np.asarray(harmonics_hz)[None, :]
    design = np.concatenate(
        [np.stack([np.ones(m), u, u * u], axis=1), np.sin(phase), np.cos(phase)], 1
    )
    # b^T (D^T D)^-1 b per spill, b = D^T x: the normal equations of a (m, 3 + 2K) design
    # (numpy's QR of it costs 100 times more where BLAS threads wait on other work)
    projections = matmul(x, design)
    coefficients = np.linalg.solve(matmul(design.T, design), projections.T)
    return np.einsum("nk,kn->n", projections, coefficients)


def _peak(grid: np.ndarray, power: np.ndarray) -> tuple[float, float]:
    """(the abscissa of the maximum of ``power`` on ``grid``, refined by a parabola through
    it and its neighbours; the parabola's second derivative there, 0 at an end)."""
    g = int(np.argmax(power))
    if g == 0 or g == grid.size - 1:
        return float(grid[g]), 0.0
    step = float(grid[1] - grid[0])
    left, centre, right = power[g - 1], power[g], power[g + 1]
    curvature = float(left - 2.0 * centre + right)
    offset = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    return float(grid[g] + offset * step), curvature / step**2


def search_mains(
    rate: np.ndarray,
    step_ms: float,
    fill_bins: int,
    nominal_hz: float,
    max_harmonic: int,
    search: float,
    nyquist_hz: float,
    resamples: int = 200,
) -> MainsSearch:
    """The frequency within ``search`` (relative) of ``nominal_hz`` [Hz] whose harmonics (up
    to ``max_harmonic``, below ``nyquist_hz`` [Hz] and below the harmonic that would reach
    its neighbour's place within the search) a joint least-squares fit by sines explains
    most power at, summed over the spills ``rate`` (N, n_bins).

    The spill is 43 ms, so a periodogram's bins are 23 Hz apart; the joint fit's power is a
    smooth function of the frequency whose peak narrows as 1 / (n T) at harmonic n, so the
    harmonics together locate it to a small fraction of a bin (the 12th harmonic moves 7 Hz
    for 1 % of 60 Hz). A grid of ``MAINS_GRID`` frequencies, the peak refined by a parabola.
    """
    x = normalised(rate, fill_bins)
    highest = max(
        1, min(max_harmonic, int(0.5 / search), int(nyquist_hz / (nominal_hz * (1 + search))))
    )
    n = np.arange(1, highest + 1)
    grid = nominal_hz * (1.0 + np.linspace(-search, search, MAINS_GRID))
    power = np.stack([harmonic_power(x, step_ms, f * n) for f in grid], axis=1)  # (N, grid)
    peak, curvature = _peak(grid, power.sum(axis=0))
    if x.shape[0] >= 3 and resamples > 1:
        rng = np.random.default_rng(0)
        draws = [
            _peak(grid, power[rng.integers(0, x.shape[0], x.shape[0])].sum(axis=0))[0]
            for _ in range(resamples)
        ]
        sigma = float(np.std(draws))
    else:  # one or two spills
        residual = float((x**2).sum()) - float(power.sum(axis=0).max())
        variance = residual / max(x.size - x.shape[0] * (3 + 2 * highest), 1)
        sigma = math.sqrt(2.0 * variance / -curvature) if curvature < 0 else math.inf
    return MainsSearch(peak, sigma, (float(grid[0]), float(grid[-1])), int(highest))


def mains_estimate(
    data: MainsSearch, model: MainsSearch, nominal_hz: float, max_harmonic: int, span_ms: float
) -> MainsEstimate:
    """The mains frequency from the search on the spills (``data``) and on the model's spills
    simulated at ``nominal_hz`` (``model``: its offset is the estimator's, removed); the
    nominal frequency is kept unless the found one is ``MAINS_SIGMAS`` standard errors away
    and beyond what the fit resolves over spills of ``span_ms`` up to ``max_harmonic``."""
    bias = model.peak_hz - nominal_hz
    found = data.peak_hz - bias
    sigma = math.hypot(data.sigma_hz, model.sigma_hz)
    resolution = MAINS_PHASE_RAD / (2.0 * np.pi * max_harmonic * span_ms * 1e-3)
    shift = abs(found - nominal_hz)
    used = found if shift > MAINS_SIGMAS * sigma and shift > resolution else nominal_hz
    return MainsEstimate(nominal_hz, found, sigma, used, bias, data.search, data.harmonics)
