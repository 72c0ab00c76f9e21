"""Closed-loop simulation of B spills under a controller, differentiable end to end.

Timing within one control step t (the same in the gymnasium env):

1. the controller sees the features built from the observations up to x_{t-1},
2. it issues a_t, which the actuator applies after the latency,
3. the model integrates the step and the monitor reports x_t.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from mu2e_ablate.sim import Disturbance, SpillModel
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.metrics import sdf

Controller = Callable[[feat.FeatureState], torch.Tensor]
"""Maps the feature state of B spills to commands a_t of shape (B,). A controller that reads
resonator features has an attribute ``resonators`` (a ``ResonatorBank``): the closed loop
builds its feature state with them."""


@dataclass
class SpillTrace:
    """What happened in B spills, each tensor of shape (B, n_steps).

    Attributes:
        delivered: spill rate reaching the experiment (no monitor noise) [nominal rate].
        observed: spill rate the monitor reported, x_t [nominal rate].
        command: commands issued, a_t in [-1, 1].
    """

    delivered: torch.Tensor
    observed: torch.Tensor
    command: torch.Tensor

    def sdf(self, fill_bins: int) -> torch.Tensor:
        """SDF of each delivered spill, shape (B,)."""
        return sdf(self.delivered, fill_bins)


def unregulated(state: feat.FeatureState) -> torch.Tensor:
    """The "Noise" baseline: no regulation, command 0."""
    return torch.zeros_like(state.error)


def advance(
    model: SpillModel,
    state: Any,
    features: feat.FeatureState,
    command: torch.Tensor,
    disturbance: Disturbance,
) -> tuple[Any, feat.FeatureState, torch.Tensor, torch.Tensor]:
    """One control step of the loop (steps 2 and 3 above) for a command already clipped to
    [-1, 1]: the one definition of the loop's timing, used here and by ``SpillTask``.

    Returns:
        (model state, feature state after observing x_t, delivered x_t, observed x_t).
    """
    features = feat.act(features, command)
    state, rate, obs = model.step(state, command, disturbance)
    features = feat.observe(features, obs, model.cfg.fill_bins)
    return state, features, rate, obs


def run_closed_loop(
    model: SpillModel, disturbance: Disturbance, controller: Controller
) -> SpillTrace:
    """Simulate whole spills of the batch under ``controller``."""
    cfg = model.cfg
    batch = disturbance.batch_size
    state = model.initial_state(disturbance)
    resonators = getattr(controller, "resonators", None)
    features = feat.initial_features(batch, model.dtype, model.device, resonators)
    delivered, observed, commands = [], [], []
    for _ in range(cfg.n_steps):
        command = torch.clamp(controller(features), -1.0, 1.0)
        state, features, rate, obs = advance(model, state, features, command, disturbance)
        delivered.append(rate)
        observed.append(obs)
        commands.append(command)
    trace = SpillTrace(
        torch.stack(delivered, 1), torch.stack(observed, 1), torch.stack(commands, 1)
    )
    for name in ("observed", "command"):
        finite = torch.isfinite(getattr(trace, name).detach())
        if not bool(finite.all()):
            step = int(torch.nonzero(~finite)[0, 1])
            raise FloatingPointError(f"non-finite {name} at step {step} of the closed loop")
    return trace
