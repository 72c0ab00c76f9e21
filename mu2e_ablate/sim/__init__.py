"""Spill simulation: disturbances, the reduced differentiable model, the tracking model,
and the interface both share (``SpillModel``)."""

from __future__ import annotations

from typing import Any, Protocol

import torch

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.disturbance import Disturbance, Episode, draw_disturbance
from mu2e_ablate.sim.reduced import ReducedSpillModel, SpillState

__all__ = [
    "Disturbance",
    "Episode",
    "ReducedSpillModel",
    "SpillModel",
    "SpillState",
    "draw_disturbance",
    "make_model",
]


class SpillModel(Protocol):
    """What the closed loop needs of a simulator backend."""

    cfg: SimConfig
    dtype: torch.dtype
    device: torch.device

    @property
    def n_steps(self) -> int:
        """Control steps per spill."""
        ...

    def initial_state(self, disturbance: Disturbance) -> Any:
        """State of the batch's spills at t = 0."""
        ...

    def step(
        self, state: Any, command: torch.Tensor, disturbance: Disturbance
    ) -> tuple[Any, torch.Tensor, torch.Tensor]:
        """Advance one control step: (next state, delivered x_t, observed x_t), rates (B,)."""
        ...


def make_model(cfg: SimConfig, device: torch.device | str | None = None) -> SpillModel:
    """The simulator of ``cfg.backend``: ``ReducedSpillModel`` or ``TrackingSpillModel``."""
    if cfg.backend == "tracking":
        from mu2e_ablate.sim.tracking import TrackingSpillModel

        return TrackingSpillModel(cfg, device)
    return ReducedSpillModel(cfg, device)
