"""The PID as a linear controller over the scaled state features: the weights K with
``K . f = K_P e + K_I I + K_D D``, one per feature column.

These are the neuralized PID's starting weights (``policy.init=pid``: the untrained agent
is the tuned PID) and the PID+R's (its resonator taps start at 0), so both start from the
same controller. ``K_I`` is multiplied by the integral's feature scale; CD, which equals D
after fill-up, takes ``K_D``; Act, Over1 and every resonator tap take 0.
"""

from __future__ import annotations

from collections.abc import Sequence

from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.task.features import FEATURE_SCALES, ResonatorBank, feature_columns


def pid_feature_weights(
    gains: PidGains, feature_names: Sequence[str], resonators: ResonatorBank | None = None
) -> list[float]:
    """Weights K of the linear actor that reproduce the PID on scaled features, one per
    column of ``feature_columns(feature_names, resonators)``; resonator taps get 0."""
    # CD (x_t - x_{t-1}) equals D after fill-up, so it takes the derivative gain.
    raw = {"P": gains.kp, "I": gains.ki, "D": gains.kd, "CD": gains.kd}
    return [
        raw.get(name, 0.0) * FEATURE_SCALES[name] if name in FEATURE_SCALES else 0.0
        for name in feature_columns(feature_names, resonators)
    ]
