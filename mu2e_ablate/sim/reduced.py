"""Reduced, differentiable model of third-integer resonant slow extraction.

Physics. The circulating beam is Gaussian in normalised phase space, so the fraction with
normalised amplitude above R is ``exp(-R^2 / 2)``. Near the 1/3 resonance the stable
triangle has size ``R(t) = c |delta(t)|`` where delta is the tune distance from the
resonance and c the ``triangle_factor``. Particles outside the triangle are extracted and
never come back, so the extracted fraction is a running maximum:

    E_in(t) = exp(-(c delta(t))^2 / 2),      E(t) = max_{s <= t} E_in(s),

and the extracted flux is ``dE/dt``. Since ``dE_in/dt = -c^2 delta E_in d(delta)/dt``, the
spill follows the tune *velocity*: a ripple line of tune amplitude A and frequency f
modulates the spill in proportion to ``2 pi f A``, so high harmonics matter more than
their amplitude suggests.

We work with the extracted fraction E rather than the circulating fraction F = 1 - E:
early in the spill F is within 1e-3 of 1 and float32 would lose its changes.

Ramp. ``delta_ramp(t)`` is the inverse of ``E_in`` for a linear extraction
``E(t) = E0 + eta t / T`` (``E0 = 1 - initial_circulating``, ``eta = extracted_fraction``),
so the spill is flat when there is no ripple and no control.

Actuator. The command ``a_t`` in [-1, 1] is held for one control step and applied after
``latency_steps`` steps; the beam-pipe screening low-passes it (first order, time constant
``1 / (2 pi f_c)``, solved exactly inside a step because the input is piecewise
constant), and the tune moves by ``actuator_gain`` per unit command. A positive command
widens the triangle and slows the spill.

Monitor. Flux leaves the septum and reaches the spill monitor after a transit-time kernel
(pure delay ``transit_delay_ms`` plus an exponential tail ``transit_tail_ms``); the
observed rate is the delivered count per 0.1 ms bin over the nominal count per bin
(``eta / n_steps``), plus monitor noise. The ideal observation is ``x_t = 1``.

Integration runs on ``substeps`` sub-steps per control step; all B spills of a batch are
advanced by the same tensor operations, and every operation is differentiable (the running
maximum's gradient is exact wherever it exists, so no smoothing is needed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.actuator import delay_command, screened_response, screening_tau_ms
from mu2e_ablate.sim.disturbance import Disturbance


@dataclass
class SpillState:
    """State of B spills between control steps (all tensors have leading dimension B).

    Attributes:
        step: index of the next control step (0 .. n_steps).
        extracted: E, fraction of the beam extracted so far (running maximum), shape (B,).
        screened_command: actuator output after the screening low-pass [command], (B,).
        pending: commands issued but not yet applied, oldest first, shape (B, L).
        arrivals: flux already extracted that will reach the monitor in the current and
            the next K-1 bins, shape (B, K) [fraction of the beam].
        uncontrolled_tune: the ramp plus the batch's ripple, delta_ramp + delta_ripple at
            every sub-step sample, shape (B, n_steps * substeps + 1) [tune]: the same for
            the whole spill, added once at the start instead of at every step.
    """

    step: int
    extracted: torch.Tensor
    screened_command: torch.Tensor
    pending: torch.Tensor
    arrivals: torch.Tensor
    uncontrolled_tune: torch.Tensor


def _transit_weights(cfg: SimConfig) -> torch.Tensor:
    """Share of the flux of each sub-step of a step that arrives k bins later.

    Shape (substeps, K), k = 0 .. K-1; each row sums to 1 (the kernel is truncated where
    its tail is below 1e-6 and renormalised).
    """
    dt = cfg.step_ms
    h = dt / cfg.substeps
    delay, tail = cfg.transit_delay_ms, cfg.transit_tail_ms
    n_lags = int(math.ceil((delay + 14.0 * tail) / dt)) + 1

    def cdf(u: torch.Tensor) -> torch.Tensor:
        return torch.where(u > delay, 1.0 - torch.exp(-(u - delay) / tail), torch.zeros_like(u))

    lag = torch.arange(n_lags, dtype=torch.float64)[:, None]
    emitted = (torch.arange(cfg.substeps, dtype=torch.float64)[None, :] + 0.5) * h
    weights = cdf((lag + 1.0) * dt - emitted) - cdf(lag * dt - emitted)
    weights = weights / weights.sum(dim=0, keepdim=True)
    return weights.T.contiguous()


class ReducedSpillModel:
    """Batched closed-loop step of the reduced extraction model (see module docstring)."""

    def __init__(self, cfg: SimConfig, device: torch.device | str | None = None) -> None:
        self.cfg = cfg
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype: torch.dtype = getattr(torch, cfg.dtype)
        n_samples = cfg.n_steps * cfg.substeps + 1
        h = cfg.step_ms / cfg.substeps
        spill_ms = cfg.n_steps * cfg.step_ms
        t_ms = torch.arange(n_samples, dtype=torch.float64) * h
        initial_extracted = 1.0 - cfg.initial_circulating
        ramp_extracted = initial_extracted + cfg.extracted_fraction * t_ms / spill_ms
        # delta_ramp inverts E_in: E = exp(-(c delta)^2 / 2).
        ramp = torch.sqrt(-2.0 * torch.log(ramp_extracted)) / cfg.triangle_factor
        self.ramp_tune = ramp.to(self.device, self.dtype)
        tau_screen_ms = screening_tau_ms(cfg)
        steps_in = torch.arange(1, cfg.substeps + 1, dtype=torch.float64) * h
        self.screen_decay = torch.exp(-steps_in / tau_screen_ms).to(self.device, self.dtype)
        self.transit_weights = _transit_weights(cfg).to(self.device, self.dtype)
        self.nominal_bin = cfg.extracted_fraction / cfg.n_steps
        self.half_c2 = 0.5 * cfg.triangle_factor**2

    @property
    def n_steps(self) -> int:
        return self.cfg.n_steps

    def _extracted_in(self, tune: torch.Tensor) -> torch.Tensor:
        return torch.exp(-self.half_c2 * tune * tune)

    def initial_state(self, disturbance: Disturbance) -> SpillState:
        """Spill start: the triangle already at its size for the tune at t = 0, nothing in transit."""
        batch = disturbance.batch_size
        uncontrolled = self.ramp_tune + disturbance.tune.to(self.device, self.dtype)
        zeros = torch.zeros(batch, device=self.device, dtype=self.dtype)
        return SpillState(
            step=0,
            extracted=self._extracted_in(uncontrolled[:, 0]),
            screened_command=zeros,
            pending=torch.zeros(
                batch, self.cfg.latency_steps, device=self.device, dtype=self.dtype
            ),
            arrivals=torch.zeros(
                batch, self.transit_weights.shape[1], device=self.device, dtype=self.dtype
            ),
            uncontrolled_tune=uncontrolled,
        )

    def step(
        self, state: SpillState, command: torch.Tensor, disturbance: Disturbance
    ) -> tuple[SpillState, torch.Tensor, torch.Tensor]:
        """Advance B spills by one control step.

        Args:
            state: state before the step.
            command: a_t, normalised quad-current command, shape (B,); clipped to [-1, 1].
            disturbance: the batch's pre-drawn disturbance.

        Returns:
            (next state, delivered spill rate x_t without monitor noise, observed x_t),
            rates shape (B,), in units of the nominal rate per bin.
        """
        cfg = self.cfg
        t = state.step
        if t >= cfg.n_steps:
            raise IndexError(f"spill is over: step {t} of {cfg.n_steps}")
        command = torch.clamp(command.to(self.dtype), -1.0, 1.0)
        applied, pending = delay_command(state.pending, command)
        screened = screened_response(
            applied[:, None], state.screened_command[:, None], self.screen_decay
        )
        lo, hi = t * cfg.substeps + 1, (t + 1) * cfg.substeps + 1
        tune = state.uncontrolled_tune[:, lo:hi] + cfg.actuator_gain * screened
        extracted_in = self._extracted_in(tune)
        running = torch.cummax(
            torch.cat([state.extracted[:, None], extracted_in], dim=1), dim=1
        ).values
        flux = torch.diff(running, dim=1)
        # Spread this step's flux over the bins it will reach, then deliver the current bin.
        arrivals = state.arrivals + flux @ self.transit_weights
        delivered = arrivals[:, 0] / self.nominal_bin
        arrivals = torch.nn.functional.pad(arrivals[:, 1:], (0, 1))
        observed = delivered + disturbance.monitor_noise[:, t]
        next_state = SpillState(
            step=t + 1,
            extracted=running[:, -1],
            screened_command=screened[:, -1],
            pending=pending,
            arrivals=arrivals,
            uncontrolled_tune=state.uncontrolled_tune,
        )
        return next_state, delivered, observed
