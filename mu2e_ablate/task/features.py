"""State features of the spill regulator: the one definition used by env, PID and tests.

The error is ``e_t = x_t - 1`` (reference 1 = nominal rate), set to 0 during the first
``fill_bins`` bins: there the monitor still fills through the transit kernel (x rises from
0) and counting that as error would wind up the integrator before the spill has begun.

| name  | definition                                   | scale (divided by)  |
|-------|----------------------------------------------|---------------------|
| P     | e_t                                          | 1                   |
| I     | sum_{s<=t} e_s                               | ``INTEGRAL_SCALE``  |
| D     | e_t - e_{t-1}                                | 1                   |
| Act   | a_{t-1}, the previous command                | 1 (in [-1, 1])      |
| CD    | x_t - x_{t-1}, zero during fill-up           | 1                   |
| Over1 | share of steps after fill-up with x_t >= 1   | 1 (in [0, 1])       |

Scales make every feature order 1 on a regulated spill; a tuned PID needs K_I ~ 0.03 per
step to cancel the 60 Hz line, for which sum(e) reaches ~10.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

INTEGRAL_SCALE = 10.0
"""Divisor of the integral feature I (sum of errors)."""

FEATURE_SCALES = {"P": 1.0, "I": INTEGRAL_SCALE, "D": 1.0, "Act": 1.0, "CD": 1.0, "Over1": 1.0}


@dataclass
class FeatureState:
    """Running quantities behind the features of B spills (tensors of shape (B,))."""

    step: int
    error: torch.Tensor
    error_sum: torch.Tensor
    prev_error: torch.Tensor
    rate: torch.Tensor
    prev_rate: torch.Tensor
    prev_action: torch.Tensor
    over_one: torch.Tensor
    counted: int


def initial_features(batch: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> FeatureState:
    """Feature state before the first observation."""
    zeros = torch.zeros(batch, dtype=dtype, device=device)
    return FeatureState(0, zeros, zeros, zeros, zeros, zeros, zeros, zeros, 0)


def observe(state: FeatureState, spill_rate: torch.Tensor, fill_bins: int) -> FeatureState:
    """Update with the observed spill rate x_t of step ``state.step``."""
    live = state.step >= fill_bins
    error = spill_rate - 1.0 if live else torch.zeros_like(spill_rate)
    rate = spill_rate if live else torch.zeros_like(spill_rate)
    over = state.over_one + (spill_rate >= 1.0).to(spill_rate.dtype) if live else state.over_one
    return FeatureState(
        step=state.step + 1,
        error=error,
        error_sum=state.error_sum + error,
        prev_error=state.error,
        rate=rate,
        prev_rate=state.rate,
        prev_action=state.prev_action,
        over_one=over,
        counted=state.counted + int(live),
    )


def act(state: FeatureState, action: torch.Tensor) -> FeatureState:
    """Record the command just issued (the next step's ``Act`` feature)."""
    return FeatureState(
        state.step, state.error, state.error_sum, state.prev_error, state.rate,
        state.prev_rate, action, state.over_one, state.counted,
    )


def raw_feature(state: FeatureState, name: str) -> torch.Tensor:
    """Unscaled feature ``name`` of B spills, shape (B,)."""
    if name == "P":
        return state.error
    if name == "I":
        return state.error_sum
    if name == "D":
        return state.error - state.prev_error
    if name == "Act":
        return state.prev_action
    if name == "CD":
        return state.rate - state.prev_rate
    if name == "Over1":
        return state.over_one / max(state.counted, 1)
    raise KeyError(f"unknown state feature {name!r}: accepted {list(FEATURE_SCALES)}")


def feature_vector(state: FeatureState, names: Sequence[str]) -> torch.Tensor:
    """Scaled features in the order ``names``, shape (B, len(names))."""
    return torch.stack([raw_feature(state, n) / FEATURE_SCALES[n] for n in names], dim=-1)
