"""Gradient tuning of the PID gains through the differentiable simulator.

Maximises the mean SDF of a fixed set of tuning spills (``Purpose.TUNE``: never the
held-out evaluation spills) over the given setting seeds with Adam on the scaled gains
``gain / GAIN_SCALES``. One gain set serves every setting, as one SRS regulator must.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.controllers.pid import GAIN_SCALES, PidController, PidGains
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import run_closed_loop


@dataclass
class TuningResult:
    gains: PidGains
    start_sdf: float
    tuned_sdf: float
    history: list[float]


def mean_sdf_of_gains(
    model: ReducedSpillModel, disturbance, gains: torch.Tensor
) -> torch.Tensor:
    """Mean SDF of the batch under a PID with ``gains`` (K_P, K_I, K_D), differentiable."""
    trace = run_closed_loop(model, disturbance, PidController(gains))
    return trace.sdf(model.cfg.fill_bins).mean()


def tune_pid_gradient(
    sim_cfg: SimConfig,
    start: PidGains,
    setting_seeds: Sequence[int],
    episodes_per_seed: int,
    iterations: int,
    lr: float,
    progress: Callable[[int, float], None] | None = None,
) -> TuningResult:
    """Adam ascent of the mean tuning-set SDF with respect to (K_P, K_I, K_D)."""
    model = ReducedSpillModel(sim_cfg)
    episodes = [Episode(s, Purpose.TUNE, i) for s in setting_seeds for i in range(episodes_per_seed)]
    disturbance = draw_disturbance(sim_cfg, episodes)
    scales = torch.tensor([GAIN_SCALES[k] for k in ("kp", "ki", "kd")], dtype=model.dtype)
    theta = (start.as_tensor(model.dtype) / scales).clone().requires_grad_(True)
    optimiser = torch.optim.Adam([theta], lr=lr)
    history: list[float] = []
    best_sdf, best_theta = -1.0, theta.detach().clone()
    for it in range(iterations + 1):
        optimiser.zero_grad()
        objective = mean_sdf_of_gains(model, disturbance, theta * scales)
        value = float(objective.detach())
        history.append(value)
        if value > best_sdf:
            best_sdf, best_theta = value, theta.detach().clone()
        if progress is not None:
            progress(it, value)
        if it == iterations:
            break
        (-objective).backward()
        optimiser.step()
    return TuningResult(PidGains.from_tensor(best_theta * scales), history[0], best_sdf, history)
