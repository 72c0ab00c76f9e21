"""Spill-quality metrics: the Spill Duty Factor and the table's relative improvements.

SDF = 1 / (1 + var(x)) = <N>^2 / <N^2>, with x the spill rate per 0.1 ms bin normalised
to mean 1 over the spill. The first ``fill_bins`` bins (transit fill-up, x rising from 0)
are excluded. An ideal spill has SDF 1; Mu2e requires SDF >= 0.6.
"""

from __future__ import annotations

import numpy as np
import torch


def sdf(spill_rate: torch.Tensor, fill_bins: int = 5) -> torch.Tensor:
    """Spill Duty Factor of each spill.

    Args:
        spill_rate: delivered counts per bin (any positive scale), shape (..., n_steps).
        fill_bins: leading bins excluded.

    Returns:
        SDF per spill, shape (...,), in (0, 1]. Differentiable.
    """
    counts = spill_rate[..., fill_bins:]
    mean = counts.mean(dim=-1)
    return mean * mean / (counts * counts).mean(dim=-1)


def sdf_numpy(spill_rate: np.ndarray, fill_bins: int = 5) -> np.ndarray:
    """``sdf`` for numpy arrays."""
    return sdf(torch.as_tensor(np.asarray(spill_rate, dtype=np.float64)), fill_bins).numpy()


def vs_pid(sdf_agent: float, sdf_pid: float) -> float:
    """Improvement of the agent over the PID baseline [%]: 100 (SDF_agent - SDF_pid) / SDF_pid."""
    return 100.0 * (sdf_agent - sdf_pid) / sdf_pid


def vs_noise(sdf_agent: float, sdf_noise: float) -> float:
    """Improvement over the unregulated spill [%]: 100 (SDF_agent - SDF_noise) / SDF_noise."""
    return 100.0 * (sdf_agent - sdf_noise) / sdf_noise


def headroom_captured(sdf_agent: float, sdf_pid: float, sdf_ceiling: float) -> float | None:
    """Share of the headroom between the PID and the ceiling the agent took:
    (SDF_agent - SDF_pid) / (SDF_ceiling - SDF_pid); None where the ceiling is not above the PID."""
    headroom = sdf_ceiling - sdf_pid
    return (sdf_agent - sdf_pid) / headroom if headroom > 0 else None


def band_variance_shares(
    spill_rate: np.ndarray,
    bin_ms: float,
    edges_hz: tuple[float, ...] = (100.0, 200.0, 500.0, 1000.0),
) -> np.ndarray:
    """Share of the spill's variance per frequency band (periodogram of x - mean).

    Bands: below edges_hz[0], between consecutive edges, above the last. Shape (..., len+1).
    """
    x = np.asarray(spill_rate, dtype=np.float64)
    x = x / x.mean(axis=-1, keepdims=True)
    power = np.abs(np.fft.rfft(x - x.mean(axis=-1, keepdims=True), axis=-1)) ** 2
    freqs = np.fft.rfftfreq(x.shape[-1], d=bin_ms * 1e-3)
    bounds = (0.0, *edges_hz, np.inf)
    shares = np.stack(
        [
            power[..., (freqs >= lo) & (freqs < hi)].sum(axis=-1)
            for lo, hi in zip(bounds[:-1], bounds[1:])
        ],
        axis=-1,
    )
    return shares / shares.sum(axis=-1, keepdims=True)
