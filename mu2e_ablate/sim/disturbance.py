"""Disturbances of the spill: power-supply ripple, coloured tune noise, monitor noise.

The tune seen by the beam is ``delta = delta_ramp + delta_ripple + delta_noise + delta_ctrl``.
This module owns the two random parts, drawn in batch with numpy before a spill is
simulated (generating them inside the control loop would cost more than the physics).

Ripple (per *setting seed*): lines at harmonics of 60 Hz,

    delta_ripple(t) = sum_k A_k sin(2 pi f_k (t + tau) + phi_k),

with ``A_k = A0_k exp(sigma_line z_k + sigma_all z_0)`` (log-normal spread between
settings) and ``phi_k`` uniform. Each *episode* jitters the amplitudes by a relative
``episode_amplitude_jitter``, the phases by ``episode_phase_jitter`` [rad] and the start of
the spill relative to the mains by a common ``tau`` of rms ``episode_timing_jitter_ms``.

Coloured noise (per episode): an Ornstein-Uhlenbeck process u of correlation time tau_n,
then a first-order low-pass v with the same time constant. A plain OU path is not
differentiable in time, and the spill follows the tune *velocity*, so the second stage is
what gives the noise a finite spill response. In discrete time with ``a = exp(-h/tau_n)``:

    u_n = a u_{n-1} + sqrt(1 - a^2) sigma_u xi_n,   v_n = a v_{n-1} + (1 - a) u_{n-1},

whose stationary variance is ``var v = sigma_u^2 (1 + a^2) / (1 + a)^2``; sigma_u is chosen
so that rms(v) = ``noise_tune_rms``, and (u_0, v_0) is drawn from the stationary joint law
so every spill starts in steady state.

Monitor noise: additive Gaussian, rms ``monitor_noise`` in units of the nominal spill rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.seeding import Purpose, episode_rng, setting_rng


@dataclass(frozen=True)
class Episode:
    """Identity of one spill: its setting, its stream and its index in that stream."""

    setting_seed: int
    purpose: Purpose
    index: int


@dataclass
class Disturbance:
    """Pre-drawn disturbance of a batch of B spills.

    Attributes:
        tune: tune disturbance (ripple + coloured noise) on the sub-step grid, shape
            (B, n_steps * substeps + 1); column 0 is the spill start, column j the end of
            sub-step j [unit tune].
        monitor_noise: additive monitor noise per control step, shape (B, n_steps)
            [nominal spill rate].
        episodes: the spills' identities (the tracking backend seeds its particles from them).
    """

    tune: torch.Tensor
    monitor_noise: torch.Tensor
    episodes: tuple[Episode, ...] = ()

    @property
    def batch_size(self) -> int:
        return int(self.tune.shape[0])


def substep_times_ms(cfg: SimConfig) -> np.ndarray:
    """Times of the sub-step grid, spill start included, shape (n_steps*substeps + 1,) [ms]."""
    h = cfg.step_ms / cfg.substeps
    return np.arange(cfg.n_steps * cfg.substeps + 1) * h


def setting_ripple(cfg: SimConfig, setting_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Ripple amplitudes [unit tune] and phases [rad] of one machine setting, shape (K,) each."""
    rng = setting_rng(setting_seed)
    n_lines = len(cfg.ripple_hz)
    z_lines = rng.standard_normal(n_lines)
    z_all = rng.standard_normal()
    amplitudes = np.asarray(cfg.ripple_tune) * np.exp(
        cfg.ripple_line_sigma * z_lines + cfg.ripple_overall_sigma * z_all
    )
    phases = rng.uniform(0.0, 2.0 * np.pi, n_lines)
    return amplitudes, phases


@njit(cache=True)
def ar1_filter(x: np.ndarray, a: float) -> np.ndarray:
    """The first-order recursion y[:, n] = x[:, n] + a y[:, n - 1], y[:, 0] = x[:, 0], along
    the last axis of ``x`` (B, n): ``scipy.signal.lfilter([1], [1, -a], x, axis=1)`` to the
    last bit (its direct form II transposed adds ``a y`` to ``x`` as this does), without
    importing ``scipy.signal`` (a second of every process's start)."""
    y = np.empty_like(x)
    for row in range(x.shape[0]):
        previous = 0.0
        for n in range(x.shape[1]):
            previous = x[row, n] + a * previous
            y[row, n] = previous
    return y


def _coloured_noise(cfg: SimConfig, xi: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """Second-order coloured noise (OU then low-pass), stationary from sample 0 [unit tune].

    Args:
        xi: unit normal draws, shape (B, n_samples); zeta: unit normal draws, shape (B,).
    """
    if cfg.noise_tune_rms == 0.0:
        return np.zeros_like(xi)
    h = cfg.step_ms / cfg.substeps
    a = float(np.exp(-h / cfg.noise_tau_ms))
    sigma_u = cfg.noise_tune_rms * (1.0 + a) / np.sqrt(1.0 + a * a)
    drive = np.sqrt(1.0 - a * a) * sigma_u * xi
    drive[:, 0] = sigma_u * xi[:, 0]
    u = ar1_filter(drive, a)
    var_v = sigma_u**2 * (1.0 + a * a) / (1.0 + a) ** 2
    cov_uv = a * sigma_u**2 / (1.0 + a)
    lowpass_in = np.empty_like(u)
    lowpass_in[:, 0] = (
        cov_uv / sigma_u**2 * u[:, 0] + np.sqrt(max(var_v - cov_uv**2 / sigma_u**2, 0.0)) * zeta
    )
    lowpass_in[:, 1:] = (1.0 - a) * u[:, :-1]
    return ar1_filter(lowpass_in, a)


def draw_disturbance(
    cfg: SimConfig,
    episodes: Sequence[Episode],
    dtype: torch.dtype | None = None,
) -> Disturbance:
    """Draw the disturbance of a batch of spills, one row per episode.

    The result is a pure function of ``cfg`` and ``episodes``: each row depends only on its
    own ``Episode`` (not on its position in the batch or on the other rows).
    """
    if len(episodes) == 0:
        raise ValueError("draw_disturbance needs at least one episode")
    t_ms = substep_times_ms(cfg)
    n_samples = t_ms.size
    freqs_per_ms = np.asarray(cfg.ripple_hz) * 1e-3
    n_lines = freqs_per_ms.size
    batch = len(episodes)
    amplitudes = np.empty((batch, n_lines))
    phases = np.empty((batch, n_lines))
    timing_ms = np.empty(batch)
    xi = np.empty((batch, n_samples))
    zeta = np.empty(batch)
    monitor = np.empty((batch, cfg.n_steps))
    setting_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for row, ep in enumerate(episodes):
        if ep.setting_seed not in setting_cache:
            setting_cache[ep.setting_seed] = setting_ripple(cfg, ep.setting_seed)
        amp0, phase0 = setting_cache[ep.setting_seed]
        rng = episode_rng(ep.setting_seed, ep.purpose, ep.index)
        amplitudes[row] = amp0 * (1.0 + cfg.episode_amplitude_jitter * rng.standard_normal(n_lines))
        phases[row] = phase0 + cfg.episode_phase_jitter * rng.standard_normal(n_lines)
        timing_ms[row] = cfg.episode_timing_jitter_ms * rng.standard_normal()
        xi[row] = rng.standard_normal(n_samples)
        zeta[row] = rng.standard_normal()
        monitor[row] = cfg.monitor_noise * rng.standard_normal(cfg.n_steps)
    # sin(w (t + tau) + phi) = sin(w t) cos(w tau + phi) + cos(w t) sin(w tau + phi):
    # the whole batch's ripple is one matrix product over the lines' sin/cos tables.
    omega_t = 2.0 * np.pi * freqs_per_ms[:, None] * t_ms[None, :]
    shift = 2.0 * np.pi * freqs_per_ms[None, :] * timing_ms[:, None] + phases
    coefficients = np.concatenate([amplitudes * np.cos(shift), amplitudes * np.sin(shift)], axis=1)
    tables = np.concatenate([np.sin(omega_t), np.cos(omega_t)], axis=0)
    tune = _coloured_noise(cfg, xi, zeta) + coefficients @ tables
    torch_dtype = dtype if dtype is not None else getattr(torch, cfg.dtype)
    return Disturbance(
        tune=torch.as_tensor(tune, dtype=torch_dtype),
        monitor_noise=torch.as_tensor(monitor, dtype=torch_dtype),
        episodes=tuple(episodes),
    )
