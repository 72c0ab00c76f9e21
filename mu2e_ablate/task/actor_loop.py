"""The closed loop under any differentiable actor (the MLP), compiled, with its exact
gradient by reverse mode.

Autograd through ``run_closed_loop`` records ~60 small tensor ops per control step and
replays them backwards: interpreter overhead, not arithmetic, fills an Adam step of an MLP
ceiling (64 spills of 430 steps; docs/performance.md has the figures). The linear loop's
forward mode (``task.linear_loop``) carries one tangent per parameter, which an MLP's
thousands of weights make dearer still.
Reverse mode needs one pass each way, whatever the number of parameters:

1. forward: the env's compiled step (``CompiledSpills``) with the actor in between,
   recording what the backward pass needs (per spill and step: the applied command, the
   screened command and extracted fraction at the step's start, the delivered rate,
   whether the actor's command lay in [-1, 1], its input features);
2. the actor's Jacobian d command / d features at every recorded input, by one batched
   autograd pass through the actor (n_spills x n_steps rows at once);
3. backward: the loop's adjoint (``adjoint.closed_loop_adjoint``) gives d SDF / d command
   at every step;
4. the parameters' gradient: one batched autograd pass through the actor with those
   command adjoints as the output's gradient.

The physics is ``advance_spills``'s (float64, equal to the torch model to rounding:
``tests/test_compiled_spills.py``); the actor sees float32 features, as a policy does in
the torch loop. ``tests/test_gradient.py`` holds value and gradient to autograd through the
torch loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from mu2e_ablate.sim import Disturbance, ReducedSpillModel
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.adjoint import closed_loop_adjoint
from mu2e_ablate.task.compiled_spills import CompiledSpills
from mu2e_ablate.task.kernel_inputs import loop_arguments
from mu2e_ablate.task.metrics import sdf_numpy

Actor = Callable[[torch.Tensor], torch.Tensor]
"""Commands before the clip, shape (N,) or (N, 1), of scaled features (N, n_columns) in
the loop's ``input_dtype``, differentiable with respect to the actor's parameters and its
input."""


class ActorLoop:
    """The compiled closed loop of ``model`` under an actor on the scaled features
    ``feature_names`` (with the resonators of ``resonators``)."""

    def __init__(
        self,
        model: ReducedSpillModel,
        feature_names: Sequence[str],
        resonators: feat.ResonatorBank | None = None,
        input_dtype: torch.dtype = torch.float32,
    ) -> None:
        self.spills = CompiledSpills(model, feature_names, resonators, reward=None)
        """The env's compiled step, which the forward pass drives (its reward unread)."""
        self.input_dtype = input_dtype
        """The dtype the actor reads its features in: float32 for an SB3 policy."""

    def mean_sdf(self, disturbance: Disturbance, actor: Actor) -> torch.Tensor:
        """Mean SDF of the batch as a float64 scalar whose gradient with respect to the
        actor's parameters is the exact one (``.backward()`` puts it in their ``.grad``)."""
        features, (applied, screened_start, extracted_start, delivered, inside) = self._forward(
            disturbance, actor
        )
        n_steps, n_spills, n_cols = features.shape
        x = torch.from_numpy(features.reshape(-1, n_cols)).requires_grad_(True)
        command = actor(x).reshape(-1)  # rows step-major: (t, b)
        (jacobian,) = torch.autograd.grad(command.sum(), x, retain_graph=True)
        by_spill = jacobian.double().numpy().reshape(n_steps, n_spills, n_cols).transpose(1, 0, 2)
        sdf, command_adjoint = closed_loop_adjoint(
            self.spills.inputs.uncontrolled,
            *loop_arguments(self.spills.constants, self.spills.columns),
            applied,
            screened_start,
            extracted_start,
            delivered,
            inside,
            np.ascontiguousarray(by_spill),
        )
        if not (np.isfinite(sdf).all() and np.isfinite(command_adjoint).all()):
            raise FloatingPointError("non-finite SDF or gradient of the compiled actor loop")
        # Value: the mean SDF. Gradient: sum over spills and steps of d mean SDF / d command
        # times d command / d parameters, which autograd forms from the actor's batch.
        weights = torch.from_numpy(command_adjoint.T.reshape(-1) / n_spills)
        surrogate = (command.double() * weights).sum()
        return surrogate - surrogate.detach() + float(sdf.mean())

    def sdf(self, disturbance: Disturbance, actor: Actor) -> np.ndarray:
        """SDF of each spill of the batch under ``actor`` (B,): the forward pass alone, no
        gradient (a learning curve's score)."""
        with torch.no_grad():
            _, (_, _, _, delivered, _) = self._forward(disturbance, actor)
        sdf = sdf_numpy(delivered, self.spills.constants.fill_bins)
        if not np.isfinite(sdf).all():
            raise FloatingPointError("non-finite SDF of the compiled actor loop")
        return sdf

    def _forward(
        self, disturbance: Disturbance, actor: Actor
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Step the batch under ``actor``; returns its input features (n_steps, B, n_columns,
        in ``input_dtype``) and the record ``closed_loop_adjoint`` reads (each (B, n_steps))."""
        spills = self.spills
        observation = spills.reset(disturbance)
        n_spills, n_steps = spills.inputs.monitor_noise.shape
        latency = spills.constants.latency
        features = np.empty(
            (n_steps, n_spills, spills.columns.n_columns),
            torch.empty(0, dtype=self.input_dtype).numpy().dtype,
        )
        applied, screened_start, extracted_start, delivered = (
            np.empty((n_spills, n_steps)) for _ in range(4)
        )
        inside = np.empty((n_spills, n_steps), np.bool_)
        for t in range(n_steps):
            features[t] = observation  # in the actor's dtype, as a policy sees them
            with torch.no_grad():
                wanted = actor(torch.from_numpy(features[t])).reshape(-1).double().numpy()
            if not np.isfinite(wanted).all():
                raise FloatingPointError(f"non-finite command at step {t} of the actor loop")
            inside[:, t] = (wanted >= -1.0) & (wanted <= 1.0)
            command = np.clip(wanted, -1.0, 1.0)
            # the state at the step's start, which the adjoint recomputes the step from
            applied[:, t] = spills.pending[:, 0] if latency else command
            screened_start[:, t] = spills.screened
            extracted_start[:, t] = spills.extracted
            step = spills.step(command)
            delivered[:, t] = step.delivered
            observation = step.observation
        return features, (applied, screened_start, extracted_start, delivered, inside)
