"""The closed loop under a linear controller, compiled, with its exact gradient.

``run_closed_loop`` records ~60 small tensor ops per control step, so one forward and
backward pass over 64 spills costs ~1.2 s of interpreter and autograd overhead, not
arithmetic. Every gradient user with a linear actor, ``a = clip(w . f + b, -1, 1)`` on
scaled features ``f`` (the PID and PID+R tuning, the ``algo=bptt`` runs and ceilings of
the neuralized PID over any state), needs only d SDF / d(w, b), a handful of numbers.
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
keep to the torch model; the env steps the same physics compiled (``task.compiled_spills``,
whose model constants, feature layout and feature values this kernel shares).

Derivatives follow autograd's conventions where a function has a kink: the clip passes
the gradient on [-1, 1] inclusive, the running maximum passes it to the latest maximiser
(``torch.cummax`` picks the last of equal values), and the Over1 share has none.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
import torch

from mu2e_ablate.sim import Disturbance, ReducedSpillModel
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.compiled_spills import (
    TAP_NOW,
    ModelConstants,
    SpillInputs,
    column_value,
    feature_layout,
)


@numba.njit(cache=True, nogil=True)  # nogil: threads of the caller (a heartbeat) run meanwhile
def _closed_loop(
    uncontrolled: np.ndarray,
    monitor_noise: np.ndarray,
    screen_decay: np.ndarray,
    transit: np.ndarray,
    nominal_bin: float,
    half_c2: float,
    actuator_gain: float,
    latency: int,
    fill_bins: int,
    codes: np.ndarray,
    index: np.ndarray,
    divisor: np.ndarray,
    feedback: np.ndarray,
    pole_squared: float,
    weights: np.ndarray,
    bias: float,
    with_gradient: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """SDF of each spill (B,) and its gradient (B, n_columns + 1) w.r.t. (w, b); the
    gradient is zeros of shape (B, 0) without ``with_gradient``."""
    n_spills = uncontrolled.shape[0]
    n_steps = monitor_noise.shape[1]
    substeps = screen_decay.shape[0]
    n_lags = transit.shape[1]
    n_cols = codes.shape[0]
    n_res = feedback.shape[0]
    n_par = n_cols + 1 if with_gradient else 0
    sdf = np.empty(n_spills)
    gradient = np.zeros((n_spills, n_par))
    # Tangents: d(quantity) / d(w_0 .. w_{n-1}, b), one row per quantity.
    d_extracted = np.empty(n_par)
    d_screened = np.empty(n_par)
    d_pending = np.empty((max(latency, 1), n_par))
    d_arrivals = np.empty((n_lags, n_par))
    d_error = np.empty(n_par)
    d_error_sum = np.empty(n_par)
    d_prev_error = np.empty(n_par)
    d_rate = np.empty(n_par)
    d_prev_rate = np.empty(n_par)
    d_prev_action = np.empty(n_par)
    d_res = np.empty((n_res, n_par))
    d_prev_res = np.empty((n_res, n_par))
    d_sum1 = np.empty(n_par)
    d_sum2 = np.empty(n_par)
    d_applied = np.empty(n_par)
    d_running = np.empty(n_par)
    d_before = np.empty(n_par)
    d_column = np.empty((n_cols, n_par))
    d_action = np.empty(n_par)
    d_new = np.empty(n_par)
    column = np.empty(n_cols)
    pending = np.empty(max(latency, 1))
    arrivals = np.empty(n_lags)
    res = np.empty(n_res)
    prev_res = np.empty(n_res)
    new_res = np.empty(n_res)
    for b in range(n_spills):
        u0 = uncontrolled[b, 0]
        extracted = np.exp(-half_c2 * u0 * u0)
        screened = 0.0
        pending[:] = 0.0
        arrivals[:] = 0.0
        error = error_sum = prev_error = rate = prev_rate = prev_action = 0.0
        over_one = 0.0
        counted = 0
        res[:] = 0.0
        prev_res[:] = 0.0
        sum1 = sum2 = 0.0
        for arr in (d_extracted, d_screened, d_error, d_error_sum, d_prev_error, d_rate):
            arr[:] = 0.0
        for arr in (d_prev_rate, d_prev_action, d_sum1, d_sum2):
            arr[:] = 0.0
        d_pending[:] = 0.0
        d_arrivals[:] = 0.0
        d_res[:] = 0.0
        d_prev_res[:] = 0.0
        for t in range(n_steps):
            # 1. The controller: a_t = clip(w . f + b) on the features up to x_{t-1}.
            action = bias
            for i in range(n_cols):
                code = codes[i]
                value = column_value(
                    code,
                    index[i],
                    error,
                    error_sum,
                    prev_error,
                    prev_action,
                    rate,
                    prev_rate,
                    over_one,
                    counted,
                    res,
                    prev_res,
                )
                column[i] = value / divisor[i]
                action += weights[i] * column[i]
                for p in range(n_par):
                    if code == 0:
                        dv = d_error[p]
                    elif code == 1:
                        dv = d_error_sum[p]
                    elif code == 2:
                        dv = d_error[p] - d_prev_error[p]
                    elif code == 3:
                        dv = d_prev_action[p]
                    elif code == 4:
                        dv = d_rate[p] - d_prev_rate[p]
                    elif code == 5:
                        dv = 0.0
                    elif code == TAP_NOW:
                        dv = d_res[index[i], p]
                    else:
                        dv = d_prev_res[index[i], p]
                    d_column[i, p] = dv / divisor[i]
            inside = -1.0 <= action <= 1.0
            action = min(max(action, -1.0), 1.0)
            for p in range(n_par):
                da = 0.0
                if inside:
                    da = 1.0 if p == n_cols else column[p]
                    for i in range(n_cols):
                        da += weights[i] * d_column[i, p]
                d_action[p] = da
            prev_action = action
            d_prev_action[:] = d_action
            # 2. The actuator: latency queue, then the screening low-pass within the step.
            if latency == 0:
                applied = action
                d_applied[:] = d_action
            else:
                applied = pending[0]
                d_applied[:] = d_pending[0]
                for q in range(latency - 1):
                    pending[q] = pending[q + 1]
                    d_pending[q] = d_pending[q + 1]
                pending[latency - 1] = action
                d_pending[latency - 1] = d_action
            # 3. The sub-steps: tune, triangle, running maximum, flux into transit.
            running = extracted
            d_running[:] = d_extracted
            base = t * substeps + 1
            for j in range(substeps):
                decay = screen_decay[j]
                now = applied + (screened - applied) * decay
                tune = uncontrolled[b, base + j] + actuator_gain * now
                extracted_in = np.exp(-half_c2 * tune * tune)
                before = running
                d_before[:] = d_running
                slope = -2.0 * half_c2 * tune * extracted_in * actuator_gain
                new_max = extracted_in >= running
                if new_max:
                    running = extracted_in
                flux = running - before
                for k in range(n_lags):
                    arrivals[k] += flux * transit[j, k]
                for p in range(n_par):
                    d_now = d_applied[p] + (d_screened[p] - d_applied[p]) * decay
                    if new_max:
                        d_running[p] = slope * d_now
                    d_flux = d_running[p] - d_before[p]
                    for k in range(n_lags):
                        d_arrivals[k, p] += d_flux * transit[j, k]
            # The screened command at the step's end: the last sub-step's value, recomputed.
            last = screen_decay[substeps - 1]
            screened = applied + (screened - applied) * last
            for p in range(n_par):
                d_screened[p] = d_applied[p] + (d_screened[p] - d_applied[p]) * last
            extracted = running
            d_extracted[:] = d_running
            # 4. The monitor: deliver the current bin, shift the transit queue.
            delivered = arrivals[0] / nominal_bin
            observed = delivered + monitor_noise[b, t]
            for p in range(n_par):
                d_new[p] = d_arrivals[0, p] / nominal_bin
            for k in range(n_lags - 1):
                arrivals[k] = arrivals[k + 1]
                d_arrivals[k] = d_arrivals[k + 1]
            arrivals[n_lags - 1] = 0.0
            d_arrivals[n_lags - 1] = 0.0
            live = t >= fill_bins
            if live:
                sum1 += delivered
                sum2 += delivered * delivered
                for p in range(n_par):
                    d_sum1[p] += d_new[p]
                    d_sum2[p] += 2.0 * delivered * d_new[p]
            # 5. The features observe x_t (d_new is d delivered = d observed; the error and
            # rate are 0 during fill-up, so are their tangents).
            if not live:
                d_new[:] = 0.0
            new_error = observed - 1.0 if live else 0.0
            new_rate = observed if live else 0.0
            if live:
                counted += 1
                if observed >= 1.0:
                    over_one += 1.0
            for r in range(n_res):
                new_res[r] = feedback[r] * res[r] - pole_squared * prev_res[r] + new_error
                for p in range(n_par):
                    d_next = feedback[r] * d_res[r, p] - pole_squared * d_prev_res[r, p] + d_new[p]
                    d_prev_res[r, p] = d_res[r, p]
                    d_res[r, p] = d_next
                prev_res[r] = res[r]
                res[r] = new_res[r]
            prev_error, prev_rate = error, rate
            error, rate = new_error, new_rate
            error_sum += new_error
            for p in range(n_par):
                d_prev_error[p] = d_error[p]
                d_prev_rate[p] = d_rate[p]
                d_error[p] = d_new[p]
                d_rate[p] = d_new[p]
                d_error_sum[p] += d_new[p]
        # SDF = <x>^2 / <x^2> = sum1^2 / (n sum2); d log SDF = 2 d sum1 / sum1 - d sum2 / sum2.
        n_live = n_steps - fill_bins
        sdf[b] = sum1 * sum1 / (n_live * sum2)
        for p in range(n_par):
            gradient[b, p] = sdf[b] * (2.0 * d_sum1[p] / sum1 - d_sum2[p] / sum2)
    return sdf, gradient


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
        self.codes, self.index, self.divisor = feature_layout(feature_names, resonators)
        self.feedback = np.array(resonators.feedback() if resonators else [], np.float64)
        self.pole_squared = resonators.pole * resonators.pole if resonators else 0.0

    @property
    def n_columns(self) -> int:
        return int(self.codes.shape[0])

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
        inputs, c = SpillInputs.of(self.model, disturbance), self.constants
        sdf, gradient = _closed_loop(
            inputs.uncontrolled,
            inputs.monitor_noise,
            c.screen_decay,
            c.transit,
            c.nominal_bin,
            c.half_c2,
            c.actuator_gain,
            c.latency,
            c.fill_bins,
            self.codes,
            self.index,
            self.divisor,
            self.feedback,
            self.pole_squared,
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
