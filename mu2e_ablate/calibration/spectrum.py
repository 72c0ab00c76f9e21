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
"""

from __future__ import annotations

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

    @property
    def log_line_power(self) -> np.ndarray:
        return np.log(self.line_power + LINE_POWER_FLOOR)

    @property
    def log_floor_power(self) -> np.ndarray:
        return np.log(self.floor_power)


class SpectrumAnalyser:
    """The statistics of spills of one length and step, at fixed candidate harmonics."""

    def __init__(
        self, n_bins: int, step_ms: float, fill_bins: int, harmonics_hz: tuple[float, ...]
    ) -> None:
        self.n_bins, self.step_ms, self.fill_bins = n_bins, step_ms, fill_bins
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
        # The shares as task.metrics.band_variance_shares computes them (a test holds the two
        # together), from the one periodogram of x.
        band_power = self.periodogram(x) @ self.share_matrix
        return SpillStatistics(
            sdf=1.0 / (1.0 + x.var(axis=1)),
            shares=band_power / band_power.sum(axis=1, keepdims=True),
            line_power=sines**2 + cosines**2,
            line_phase=np.arctan2(cosines, sines),
            floor_power=self.periodogram(residual) @ self.floor_matrix,
            envelope_slope=2.0 * coefficients[:, 1],
        )
