"""Per-step rewards of the spill regulator: the one definition used by env and tests.

- ``ema``: ``EMA_t = alpha |e_t| + (1 - alpha) EMA_{t-1}`` (EMA_{-1} = 0), reward ``-EMA_t``.
- ``sum``: reward ``-sum_{s<=t} |e_s|``, minus the running sum of absolute errors.

``e_t`` is the error of ``mu2e_ablate.task.features`` (zero during transit fill-up).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mu2e_ablate.config.schema import EmaReward, RewardConfig, SumReward


@dataclass
class RewardState:
    """Running quantity of the reward (EMA or sum of |e|), shape (B,)."""

    accumulator: torch.Tensor


def initial_reward(
    batch: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> RewardState:
    return RewardState(torch.zeros(batch, dtype=dtype, device=device))


def reward_step(
    cfg: RewardConfig, state: RewardState, error: torch.Tensor
) -> tuple[RewardState, torch.Tensor]:
    """Advance the reward by one step; returns (new state, reward of shape (B,))."""
    magnitude = error.abs()
    if isinstance(cfg, EmaReward):
        acc = cfg.alpha * magnitude + (1.0 - cfg.alpha) * state.accumulator
    elif isinstance(cfg, SumReward):
        acc = state.accumulator + magnitude
    else:
        raise TypeError(
            f"unknown reward schema {type(cfg).__name__}: accepted EmaReward, SumReward"
        )
    return RewardState(acc), -acc
