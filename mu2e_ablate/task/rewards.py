"""Per-step rewards of the spill regulator: the one definition used by env and tests.

- ``ema``: ``EMA_t = alpha |e_t| + (1 - alpha) EMA_{t-1}`` (EMA_{-1} = 0), reward ``-EMA_t``.
- ``sum``: reward ``-sum_{s<=t} |e_s|``, minus the running sum of absolute errors.
- ``sdf``: 0 at every step but the last, where it is the spill's SDF (``task.metrics.sdf``
  of the delivered rate, fill-up excluded): an episode's return is the table's metric.

``e_t`` is the error of ``mu2e_ablate.task.features`` (zero during transit fill-up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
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
            f"unknown reward schema {type(cfg).__name__}: accepted EmaReward, SumReward "
            "(SdfReward is a whole-spill reward: SpillSdf)"
        )
    return RewardState(acc), -acc


@dataclass
class SpillSdf:
    """The ``sdf`` reward's running sums of the delivered rate over the scored bins (from
    ``fill_bins`` on), shape (B,) each: SDF = S1^2 / (n S2) = <N>^2 / <N^2>, the table's
    metric (``task.metrics.sdf``) of the spill so far."""

    s1: np.ndarray
    s2: np.ndarray
    bins: int

    @classmethod
    def start(cls, batch: int) -> SpillSdf:
        return cls(np.zeros(batch), np.zeros(batch), 0)

    def add(self, delivered: np.ndarray, step: int, fill_bins: int) -> None:
        """Count the delivered rate of control step ``step`` (0-based), if it is scored."""
        if step >= fill_bins:
            self.s1 += delivered
            self.s2 += delivered * delivered
            self.bins += 1

    def value(self) -> np.ndarray:
        """SDF of each spill over its scored bins so far [1]."""
        return self.s1 * self.s1 / (self.bins * self.s2)
