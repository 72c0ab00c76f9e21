"""The closed loop under a linear controller, compiled, with its exact gradient.

``run_closed_loop`` records ~60 small tensor ops per control step, so a forward and
backward pass over 64 spills is interpreter and autograd overhead, not arithmetic
(docs/performance.md has the figures). Every gradient user with a linear actor,
``a = clip(w . f + b, -1, 1)`` on scaled features ``f`` (the PID and PID+R tuning, the
``algo=bptt`` runs and ceilings of the neuralized PID over any state), needs only
d SDF / d(w, b), a handful of numbers.
This module computes them in one compiled pass (numba) by *forward-mode*
differentiation: next to every state variable of the loop (extracted fraction, screened
command, latency queue, arrivals in transit, the features' running sums and resonators)
it carries its derivative with respect to each of the ``len(w) + 1`` parameters. The
cost is that of ``len(w) + 2`` forward passes, so a few milliseconds per batch.

The physics and the timing are those of ``ReducedSpillModel.step``, ``features.observe``
and ``closed_loop.run_closed_loop`` line by line (see their docstrings); the test suite
checks value and gradient against autograd through those modules in float64. The kernel
always computes in float64: with ``sim.dtype=float32`` its value differs from the torch
loop's in the 6th-7th digit. Held-out evaluation and the MLP's and SAC's learning curves
keep to the torch model; the env steps the same physics compiled (``task.compiled_spills``;
both drivers build their kernel's inputs in ``task.kernel_inputs``, and both kernels are in
``task.kernels``, which writes the step once for the two).

Derivatives follow autograd's conventions where a function has a kink: the clip passes
the gradient on [-1, 1] inclusive, the running maximum passes it to the latest maximiser
(``torch.cummax`` picks the last of equal values), and the Over1 share has none.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from mu2e_ablate.sim import Disturbance, ReducedSpillModel
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.kernel_inputs import (
    FeatureColumns,
    ModelConstants,
    SpillInputs,
    loop_arguments,
)
from mu2e_ablate.task.kernels import linear_closed_loop


class LinearLoop:
    """The compiled closed loop of ``model`` under ``a = clip(w . f + b)`` on the scaled
    features ``feature_names`` (with the resonators of ``resonators``)."""

    def __init__(
        self,
        model: ReducedSpillModel,
        feature_names: Sequence[str],
        resonators: feat.ResonatorBank | None = None,
    ) -> None:
        self.model = model
        self.constants = ModelConstants.of(model)
        self.columns = FeatureColumns.of(feature_names, resonators)

    @property
    def n_columns(self) -> int:
        return self.columns.n_columns

    def sdf_and_gradient(
        self, disturbance: Disturbance, weights: np.ndarray, bias: float, with_gradient: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """SDF of each spill of the batch (B,) and d SDF / d(w, b) (B, n_columns + 1)."""
        if weights.shape != (self.n_columns,):
            raise ValueError(f"weights of shape {weights.shape}: expected ({self.n_columns},)")
        if not (np.isfinite(weights).all() and np.isfinite(bias)):
            raise FloatingPointError(
                f"non-finite linear actor: weights {weights.tolist()}, bias {bias}"
            )
        inputs = SpillInputs.of(self.model, disturbance)
        sdf, gradient = linear_closed_loop(
            inputs.uncontrolled,
            inputs.monitor_noise,
            *loop_arguments(self.constants, self.columns),
            np.ascontiguousarray(weights, dtype=np.float64),
            float(bias),
            with_gradient,
        )
        if not (np.isfinite(sdf).all() and np.isfinite(gradient).all()):
            # The torch loop raises on a non-finite observation or command; so does this one.
            spill = int(np.nonzero(~np.isfinite(sdf) | ~np.isfinite(gradient).all(axis=1))[0][0])
            raise FloatingPointError(
                f"non-finite SDF or gradient of spill {spill} of the compiled loop"
            )
        return sdf, gradient

    def mean_sdf(
        self, disturbance: Disturbance, weights: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        """Mean SDF of the batch as a scalar tensor, differentiable w.r.t. ``weights`` (n,)
        and ``bias`` (a scalar or shape (1,)): autograd carries the gradient on to whatever
        they were computed from (scaled PID gains, a policy's linear layer)."""
        return _MeanSdf.apply(weights, bias, self, disturbance)


class _MeanSdf(torch.autograd.Function):
    """Mean SDF with the kernel's forward-mode gradient as its backward."""

    @staticmethod
    def forward(
        ctx: Any,
        weights: torch.Tensor,
        bias: torch.Tensor,
        loop: LinearLoop,
        disturbance: Disturbance,
    ) -> torch.Tensor:
        need = weights.requires_grad or bias.requires_grad
        w = weights.detach().double().cpu().numpy().reshape(-1)
        sdf, gradient = loop.sdf_and_gradient(
            disturbance, w, float(bias.detach().reshape(())), need
        )
        ctx.weights_meta = (weights.shape, weights.dtype, weights.device)
        ctx.bias_meta = (bias.shape, bias.dtype, bias.device)
        ctx.mean_gradient = gradient.mean(axis=0) if need else None
        return torch.tensor(float(sdf.mean()), dtype=weights.dtype, device=weights.device)

    @staticmethod
    def backward(ctx: Any, grad_output: torch.Tensor) -> tuple[Any, ...]:
        g = torch.as_tensor(ctx.mean_gradient) * grad_output.double().cpu()
        shape, dtype, device = ctx.weights_meta
        grad_w = g[:-1].reshape(shape).to(dtype=dtype, device=device)
        shape, dtype, device = ctx.bias_meta
        grad_b = g[-1].reshape(shape).to(dtype=dtype, device=device)
        return grad_w, grad_b, None, None
