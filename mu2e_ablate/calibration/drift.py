"""A slow drift in the spills: their power below the lowest candidate line against the fitted
model's, reported as a named misfit (the fit's statistics are of the spills less a trend).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mu2e_ablate.calibration.spectrum import SpillStatistics


@dataclass(frozen=True)
class DriftCheck:
    """The spills' power below the lowest candidate line (``SpillStatistics.slow_power``: a
    slow drift of the rate, lines removed) against the fitted model's. The fit's statistics
    are of the spills less a quadratic trend each, so such a drift does not move the keys;
    the preset has no drift, and this says how much of one the data had."""

    below_hz: float
    ratio: float
    """Mean measured slow power / the model's mean."""
    error: float
    """1-sigma of ``ratio`` for as many spills as measured, from the model's spread."""
    sdf_measured: float
    """Median SDF of the spills as they are (drift included)."""
    sdf_model: float
    """The model's, alike."""

    @property
    def misfit(self) -> bool:
        """The measured slow power exceeds the model's by more than 3 of its errors."""
        return self.ratio - 1.0 > 3.0 * self.error

    def describe(self) -> str:
        verdict = (
            "a slow drift the preset does not have: the fit's statistics are of the spills "
            f"less a quadratic trend each; as they are, their median SDF is "
            f"{self.sdf_measured:.3f}, the model's {self.sdf_model:.3f}"
            if self.misfit
            else "within the model's"
        )
        return (
            f"drift: the power below {self.below_hz:.4g} Hz is {self.ratio:.2f} times the "
            f"model's (+- {self.error:.2f}): {verdict}"
        )


def drift_check(
    measured: SpillStatistics, simulated: SpillStatistics, below_hz: float
) -> DriftCheck:
    """``DriftCheck`` of measured spills against the model's simulated ones (analysed with
    and without the trend: ``sdf`` here is taken as it is, so pass raw-SDF statistics)."""
    n = measured.slow_power.size
    mean = float(simulated.slow_power.mean())
    ratio = float(measured.slow_power.mean()) / mean
    error = float(simulated.slow_power.std()) / mean / math.sqrt(n)
    return DriftCheck(
        below_hz, ratio, error, float(np.median(measured.sdf)), float(np.median(simulated.sdf))
    )
