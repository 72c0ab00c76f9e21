"""Macro-particle tracking backend: validates the reduced model.

Physics. Each turn (``revolution_us`` = 1.695 us, 25,369 turns per 43 ms spill) the
particles of a spill, in normalised phase space (x, p) [sigma], rotate by the phase
advance ``mu = 2 pi (1/3 + delta)`` and receive a thin sextupole kick:

    (x, p) <- R(mu) (x, p),      p <- p + S x^2,

a Henon-type map whose stable region near the third-integer resonance is a triangle with
inscribed radius ~ 4 pi delta / S (Kobayashi). Particles outside it stream out along the
separatrix arms; one whose x passes ``septum_sigma`` is extracted and counted in the
0.1 ms bin of that turn. The tune distance ``delta`` per turn is the reduced model's:
the same ramp, the same ripple and noise (interpolated from the sub-step grid to the
turns) and the same actuator (latency, screening, gain), so the two backends see the same
disturbance and the same control.

The reduced model compresses this into two constants: ``triangle_factor`` c (the extracted
fraction is exp(-(c delta)^2 / 2)) and the transit kernel (septum crossing after a delay and
an exponential tail). ``fit_triangle_factor`` and ``fit_transit`` measure them from
tracking; with S = 0.042 the fitted c is close to the preset 372 (see
``mu2e-ablate validate``).

Particles: a Gaussian beam of ``tracking_particles`` macro-particles per spill, drawn from
a generator keyed by the spill's episode, held ``tracking_prep_turns`` turns at the initial
tune so the part outside the initial triangle (1 - F0) has left before the spill starts.
Not differentiable; spills of a batch are tracked one after another.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.actuator import delay_command, screened_response, screening_tau_ms
from mu2e_ablate.sim.disturbance import Disturbance, substep_times_ms

_PARTICLE_TAG = 0x7AC4


@dataclass
class TrackingState:
    """State of B tracked spills between control steps."""

    step: int
    x: list[np.ndarray]
    p: list[np.ndarray]
    screened_command: torch.Tensor
    pending: torch.Tensor
    turn_tune: np.ndarray
    """Ramp + disturbance tune per turn of the spill, shape (B, n_turns) [unit tune]."""


def one_turn(
    x: np.ndarray, p: np.ndarray, delta: float, strength: float
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation by 2 pi (1/3 + delta), then the thin sextupole kick."""
    mu = 2.0 * math.pi * (1.0 / 3.0 + delta)
    c, s = math.cos(mu), math.sin(mu)
    x, p = x * c + p * s, p * c - x * s
    p += strength * x * x
    return x, p


@njit(cache=True)
def track(
    x: np.ndarray, p: np.ndarray, tunes: np.ndarray, strength: float, septum: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track particles through ``len(tunes)`` turns; returns (x, p, extracted per turn).

    ``one_turn`` on every particle, then the extracted ones (x beyond ``septum``) removed,
    the others kept in their order: compiled, since a spill is 25,369 turns of a few
    thousand particles and numpy's per-call overhead per turn was most of the time. The
    arithmetic is ``one_turn``'s, operation for operation (tests/test_tracking.py holds the
    two to the last bit).
    """
    n = x.size
    x, p = x.copy(), p.copy()
    counts = np.zeros(len(tunes), dtype=np.int64)
    for turn in range(len(tunes)):
        mu = 2.0 * math.pi * (1.0 / 3.0 + tunes[turn])
        c, s = math.cos(mu), math.sin(mu)
        kept = 0
        for i in range(n):
            xi = x[i] * c + p[i] * s
            pi = p[i] * c - x[i] * s
            pi = pi + strength * xi * xi
            if xi > septum:
                counts[turn] += 1
            else:
                x[kept], p[kept] = xi, pi
                kept += 1
        n = kept
    return x[:n], p[:n], counts


class TrackingSpillModel:
    """Same interface as ``ReducedSpillModel``: ``initial_state`` and ``step``."""

    def __init__(self, cfg: SimConfig, device: torch.device | str | None = None) -> None:
        from mu2e_ablate.sim.reduced import ReducedSpillModel

        self.cfg = cfg
        self.device = torch.device("cpu")
        self.dtype: torch.dtype = getattr(torch, cfg.dtype)
        reduced = ReducedSpillModel(cfg)  # the ramp and the actuator constants are shared
        self.ramp_tune = reduced.ramp_tune.double().numpy()
        self.nominal_bin = cfg.extracted_fraction / cfg.n_steps
        rev_ms = cfg.revolution_us * 1e-3
        spill_ms = cfg.n_steps * cfg.step_ms
        self.n_turns = int(spill_ms / rev_ms)
        self.turn_ms = (np.arange(self.n_turns) + 1.0) * rev_ms
        bins = np.minimum((self.turn_ms / cfg.step_ms).astype(int), cfg.n_steps - 1)
        self.step_turns = [np.flatnonzero(bins == k) for k in range(cfg.n_steps)]
        self.tau_screen_ms = screening_tau_ms(cfg)
        self.substep_ms = substep_times_ms(cfg)

    @property
    def n_steps(self) -> int:
        return self.cfg.n_steps

    def initial_state(self, disturbance: Disturbance) -> TrackingState:
        cfg = self.cfg
        if not disturbance.episodes:
            raise ValueError("the tracking backend needs a disturbance drawn with its episodes")
        xs, ps, turn_tunes = [], [], []
        for row, ep in enumerate(disturbance.episodes):
            tune_sub = self.ramp_tune + disturbance.tune[row].double().numpy()
            turn_tunes.append(np.interp(self.turn_ms, self.substep_ms, tune_sub))
            rng = np.random.default_rng([_PARTICLE_TAG, ep.setting_seed, int(ep.purpose), ep.index])
            x = rng.standard_normal(cfg.tracking_particles)
            p = rng.standard_normal(cfg.tracking_particles)
            prep = np.full(cfg.tracking_prep_turns, tune_sub[0])
            x, p, _ = track(x, p, prep, cfg.sextupole_strength, cfg.septum_sigma)
            xs.append(x)
            ps.append(p)
        batch = disturbance.batch_size
        zeros = torch.zeros(batch, dtype=self.dtype)
        return TrackingState(
            0,
            xs,
            ps,
            zeros,
            torch.zeros(batch, cfg.latency_steps, dtype=self.dtype),
            np.stack(turn_tunes),
        )

    def step(self, state: TrackingState, command: torch.Tensor, disturbance: Disturbance):
        """Track every spill through the turns of one control step (see ``ReducedSpillModel.step``)."""
        cfg = self.cfg
        t = state.step
        if t >= cfg.n_steps:
            raise IndexError(f"spill is over: step {t} of {cfg.n_steps}")
        command = torch.clamp(command.detach().to(self.dtype), -1.0, 1.0)
        applied, pending = delay_command(state.pending, command)
        turns = self.step_turns[t]
        since_start = self.turn_ms[turns] - t * cfg.step_ms
        decay = np.exp(-since_start / self.tau_screen_ms)
        delivered = np.zeros(len(state.x))
        screened_end = np.zeros(len(state.x))
        xs, ps = list(state.x), list(state.p)
        for row in range(len(xs)):
            u, y0 = float(applied[row]), float(state.screened_command[row])
            # over the step's turns: u and y0 as 0-d arrays (the same IEEE operations as floats)
            screened = screened_response(np.asarray(u), np.asarray(y0), decay)
            tunes = state.turn_tune[row, turns] + cfg.actuator_gain * screened
            xs[row], ps[row], counts = track(
                xs[row], ps[row], tunes, cfg.sextupole_strength, cfg.septum_sigma
            )
            delivered[row] = counts.sum() / (cfg.tracking_particles * self.nominal_bin)
            screened_end[row] = screened_response(
                u, y0, math.exp(-cfg.step_ms / self.tau_screen_ms)
            )
        rate = torch.as_tensor(delivered, dtype=self.dtype)
        observed = rate + disturbance.monitor_noise[:, t].to(self.dtype)
        nxt = TrackingState(
            t + 1, xs, ps, torch.as_tensor(screened_end, dtype=self.dtype), pending, state.turn_tune
        )
        return nxt, rate, observed


def surviving_fraction(
    cfg: SimConfig, delta: float, particles: int = 40000, turns: int = 3000, seed: int = 0
) -> float:
    """Share of a Gaussian beam still circulating after ``turns`` turns at a fixed tune distance."""
    rng = np.random.default_rng([_PARTICLE_TAG, 0xF17, seed])
    x, p = rng.standard_normal(particles), rng.standard_normal(particles)
    x, _, _ = track(x, p, np.full(turns, delta), cfg.sextupole_strength, cfg.septum_sigma)
    return x.size / particles


def fit_triangle_factor(cfg: SimConfig, deltas: np.ndarray | None = None) -> dict[str, object]:
    """c(delta) = sqrt(-2 ln E) / delta from the static extracted fraction E at each delta,
    over the spill's range of delta, and their extraction-weighted mean."""
    if deltas is None:
        deltas = np.geomspace(1.2e-3, 6e-3, 6)
    factors, extracted = [], []
    for delta in deltas:
        e = 1.0 - surviving_fraction(cfg, float(delta))
        extracted.append(e)
        factors.append(math.sqrt(-2.0 * math.log(e)) / delta if 0.0 < e < 1.0 else math.nan)
    factors_arr = np.asarray(factors)
    ok = np.isfinite(factors_arr)
    return {
        "deltas": [float(d) for d in deltas],
        "extracted": [float(e) for e in extracted],
        "triangle_factor_per_delta": [float(f) for f in factors_arr],
        "triangle_factor": float(np.mean(factors_arr[ok])),
    }


def fit_transit(
    cfg: SimConfig, delta: float = 2.5e-3, step: float = 2e-4, particles: int = 40000
) -> dict[str, float]:
    """Delay and exponential tail of the septum crossing after a sudden tune step.

    A beam settled at ``delta`` is moved to ``delta - step``; the turns until each newly
    unstable particle reaches the septum give the kernel: the delay is their 5th
    percentile, the tail their mean minus the delay (an exponential's mean) [ms].
    """
    rng = np.random.default_rng([_PARTICLE_TAG, 0x7A5, 0])
    x, p = rng.standard_normal(particles), rng.standard_normal(particles)
    x, p, _ = track(x, p, np.full(3000, delta), cfg.sextupole_strength, cfg.septum_sigma)
    _, _, counts = track(
        x, p, np.full(3000, delta - step), cfg.sextupole_strength, cfg.septum_sigma
    )
    turns = np.repeat(np.arange(counts.size) + 1, counts)
    rev_ms = cfg.revolution_us * 1e-3
    delay = float(np.percentile(turns, 5)) * rev_ms
    return {
        "delta": delta,
        "step": step,
        "released": int(counts.sum()),
        "transit_delay_ms": delay,
        "transit_tail_ms": float(turns.mean()) * rev_ms - delay,
        "median_ms": float(np.median(turns)) * rev_ms,
    }
