"""Unregulated spills of the reduced model in one vectorised pass (no control loop).

With the command held at 0 the actuator does nothing, so the tune of every sub-step is
known before the spill starts (ramp + ripple + coloured noise) and the reduced model's
running maximum of the extracted fraction, its flux and the transit kernel can be taken
over the whole spill at once: ``sim.ReducedSpillModel`` stepped with a = 0, in float64
numpy (``tests/test_calibration.py`` holds the two together to 1e-12).

The fit simulates the same spills under a few hundred candidate sets of disturbance keys.
``SpillSampler`` draws their random numbers once, in the order ``sim.draw_disturbance``
draws them (so a fitted preset simulates the very spills the fit saw), and rebuilds only
what a key changes: the lines' amplitudes and phases, and the coloured noise's filter when
its correlation time moves. Common random numbers make the fit's objective a smooth
function of the keys.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numba
import numpy as np
import torch

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.disturbance import Episode, _coloured_noise, substep_times_ms
from mu2e_ablate.sim.reduced import _transit_weights
from mu2e_ablate.sim.seeding import episode_rng, setting_rng

FIT_SETTING_SEED = 1_000_000
"""First setting seed of the fit's simulated spills: far from the seeds a study uses."""


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` in float64 through torch, on the one thread ``util.process`` gives it: numpy's
    own BLAS starts a thread per core, and on a machine busy with other work those threads
    wait on each other (measured: a (256, 425) x (425, 35) product 14 ms through numpy with
    two threads, 0.5 ms with one)."""
    return (
        torch.from_numpy(np.ascontiguousarray(a)) @ torch.from_numpy(np.ascontiguousarray(b))
    ).numpy()


def ramp_tune(cfg: SimConfig) -> np.ndarray:
    """delta_ramp at every sub-step sample, shape (n_steps * substeps + 1,) [unit tune]:
    the inverse of E_in for a linear extraction (see ``sim.reduced``)."""
    t_ms = substep_times_ms(cfg)
    extracted = (1.0 - cfg.initial_circulating) + cfg.extracted_fraction * t_ms / (
        cfg.n_steps * cfg.step_ms
    )
    return np.sqrt(-2.0 * np.log(extracted)) / cfg.triangle_factor


@numba.njit(cache=True, nogil=True)
def _spill_kernel(
    ramp: np.ndarray, tune: np.ndarray, half_c2: float, weights: np.ndarray, out: np.ndarray
) -> None:
    """``out[b, t]`` += the flux of spill b delivered in bin t: the running maximum of
    E_in = exp(-c^2 delta^2 / 2) over the sub-steps, its increments spread by the transit
    weights (substeps, K) over the bins they reach."""
    batch, n_steps = out.shape
    substeps, n_lags = weights.shape
    for b in range(batch):
        delta = ramp[0] + tune[b, 0]
        running = np.exp(-half_c2 * delta * delta)
        for t in range(n_steps):
            for j in range(substeps):
                i = t * substeps + j + 1
                delta = ramp[i] + tune[b, i]
                extracted = np.exp(-half_c2 * delta * delta)
                if extracted > running:
                    flux = extracted - running
                    running = extracted
                    for k in range(min(n_lags, n_steps - t)):
                        out[b, t + k] += flux * weights[j, k]


def spill_from_tune(cfg: SimConfig, disturbance_tune: np.ndarray) -> np.ndarray:
    """Delivered spill rate per control step of unregulated spills from their tune
    disturbance on the sub-step grid (ramp not included), shape (B, n_steps * substeps + 1)
    -> (B, n_steps) [nominal rate]."""
    tune = np.ascontiguousarray(disturbance_tune, dtype=np.float64)
    out = np.zeros((tune.shape[0], cfg.n_steps))
    weights = np.ascontiguousarray(_transit_weights(cfg).numpy())
    _spill_kernel(ramp_tune(cfg), tune, 0.5 * cfg.triangle_factor**2, weights, out)
    return out / (cfg.extracted_fraction / cfg.n_steps)


class SpillSampler:
    """The random numbers of a fixed batch of spills, and their unregulated spills under any
    values of the disturbance keys (the lines' frequencies stay those of ``cfg``).

    Args:
        cfg: the simulator; its ``ripple_hz`` fixes the number of lines (and so the draws).
        episodes: the spills, one row each.
        moment_matched: standardise the settings' log-normal draws over the batch (each
            line's and the common one: mean 0, rms 1), so the batch's line amplitudes have
            the preset's median exactly; the fit's spills are then a sample of the preset's
            distribution without the batch's own sampling error in the medians (a variance
            reduction, "moment matching" of the draws). Off, the spills are
            ``sim.draw_disturbance``'s.
    """

    def __init__(
        self, cfg: SimConfig, episodes: Sequence[Episode], *, moment_matched: bool = False
    ) -> None:
        if len(episodes) == 0:
            raise ValueError("SpillSampler needs at least one episode")
        self.cfg, self.episodes = cfg, tuple(episodes)
        n_lines, n_samples, batch = (
            len(cfg.ripple_hz),
            cfg.n_steps * cfg.substeps + 1,
            len(episodes),
        )
        self.z_lines = np.empty((batch, n_lines))
        self.z_all = np.empty((batch, 1))
        self.setting_phase = np.empty((batch, n_lines))
        self.amplitude_draw = np.empty((batch, n_lines))
        self.phase_draw = np.empty((batch, n_lines))
        self.timing_draw = np.empty((batch, 1))
        self.xi = np.empty((batch, n_samples))
        self.zeta = np.empty(batch)
        self.monitor_draw = np.empty((batch, cfg.n_steps))
        for row, ep in enumerate(episodes):  # the order of sim.disturbance's draws
            setting = setting_rng(ep.setting_seed)
            self.z_lines[row] = setting.standard_normal(n_lines)
            self.z_all[row] = setting.standard_normal()
            self.setting_phase[row] = setting.uniform(0.0, 2.0 * np.pi, n_lines)
            rng = episode_rng(ep.setting_seed, ep.purpose, ep.index)
            self.amplitude_draw[row] = rng.standard_normal(n_lines)
            self.phase_draw[row] = rng.standard_normal(n_lines)
            self.timing_draw[row] = rng.standard_normal()
            self.xi[row] = rng.standard_normal(n_samples)
            self.zeta[row] = rng.standard_normal()
            self.monitor_draw[row] = rng.standard_normal(cfg.n_steps)
        if moment_matched and batch > 2:
            for draws in (self.z_lines, self.z_all):
                draws -= draws.mean(axis=0)
                draws /= draws.std(axis=0)
        t_ms = substep_times_ms(cfg)
        self.freqs_per_ms = np.asarray(cfg.ripple_hz) * 1e-3
        omega_t = 2.0 * np.pi * self.freqs_per_ms[:, None] * t_ms[None, :]
        self.tables = np.concatenate([np.sin(omega_t), np.cos(omega_t)], axis=0)
        self._unit_noise: dict[float, np.ndarray] = {}

    def unit_noise(self, tau_ms: float) -> np.ndarray:
        """Coloured noise of rms 1 and correlation time ``tau_ms``, shape (B, n_samples)."""
        if tau_ms not in self._unit_noise:
            if len(self._unit_noise) > 64:
                self._unit_noise.clear()
            unit = replace(self.cfg, noise_tune_rms=1.0, noise_tau_ms=tau_ms)
            self._unit_noise[tau_ms] = _coloured_noise(unit, self.xi, self.zeta)
        return self._unit_noise[tau_ms]

    def ripple(self, cfg: SimConfig) -> np.ndarray:
        """The ripple of ``cfg``'s keys on these spills, shape (B, n_samples) [unit tune]."""
        amplitudes = np.asarray(cfg.ripple_tune)[None, :] * np.exp(
            cfg.ripple_line_sigma * self.z_lines + cfg.ripple_overall_sigma * self.z_all
        )
        amplitudes = amplitudes * (1.0 + cfg.episode_amplitude_jitter * self.amplitude_draw)
        phases = self.setting_phase + cfg.episode_phase_jitter * self.phase_draw
        timing_ms = cfg.episode_timing_jitter_ms * self.timing_draw
        shift = 2.0 * np.pi * self.freqs_per_ms[None, :] * timing_ms + phases
        coefficients = np.concatenate(
            [amplitudes * np.cos(shift), amplitudes * np.sin(shift)], axis=1
        )
        return matmul(coefficients, self.tables)

    def tune(self, cfg: SimConfig) -> np.ndarray:
        """Disturbance of ``cfg`` (ripple + coloured noise), as ``sim.draw_disturbance``'s."""
        tune = self.ripple(cfg)
        if cfg.noise_tune_rms > 0.0:
            tune = tune + cfg.noise_tune_rms * self.unit_noise(cfg.noise_tau_ms)
        return tune

    def spills(self, cfg: SimConfig, *, observed: bool = True) -> np.ndarray:
        """Unregulated spill rate of these spills under ``cfg``, shape (B, n_steps)
        [nominal rate]; ``observed``: with the monitor noise, as a spill monitor records."""
        rate = spill_from_tune(cfg, self.tune(cfg))
        return rate + cfg.monitor_noise * self.monitor_draw if observed else rate


def unregulated_spills(
    cfg: SimConfig, episodes: Sequence[Episode], *, observed: bool = True
) -> np.ndarray:
    """Unregulated spill rate of ``episodes`` under ``cfg``, shape (B, n_steps) [nominal rate]."""
    return SpillSampler(cfg, episodes).spills(cfg, observed=observed)
