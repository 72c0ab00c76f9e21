"""Discrete PID spill regulator, vectorised over the batch.

    a_t = K_P e_t + K_I sum_{s<=t} e_s + K_D (e_t - e_{t-1}) / dt,

with dt one control step (so K_I is per step and K_D in steps) and e the error of
``mu2e_ablate.task.features``. The controller reads the same feature state as every other
controller, so PID, env and neuralized-PID policy agree on what P, I and D are.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mu2e_ablate.task import features as feat

GAIN_SCALES = {"kp": 0.01, "ki": 0.005, "kd": 0.01}
"""Typical size of each gain; tuning works on gain / scale so Adam sees order-1 numbers."""


@dataclass(frozen=True)
class PidGains:
    """PID gains: K_P [command / unit error], K_I [command / unit error / step], K_D [command * step / unit error]."""

    kp: float
    ki: float
    kd: float

    def as_tensor(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        return torch.tensor([self.kp, self.ki, self.kd], dtype=dtype)

    @classmethod
    def from_tensor(cls, gains: torch.Tensor) -> PidGains:
        kp, ki, kd = (float(v) for v in gains.detach().cpu())
        return cls(kp, ki, kd)


class PidController:
    """PID over the feature state; ``gains`` may be a tensor that requires grad (tuning)."""

    def __init__(self, gains: PidGains | torch.Tensor) -> None:
        self.gains = gains.as_tensor() if isinstance(gains, PidGains) else gains

    def __call__(self, state: feat.FeatureState) -> torch.Tensor:
        gains = self.gains.to(state.error.dtype)
        return (
            gains[0] * feat.raw_feature(state, "P")
            + gains[1] * feat.raw_feature(state, "I")
            + gains[2] * feat.raw_feature(state, "D")
        )
