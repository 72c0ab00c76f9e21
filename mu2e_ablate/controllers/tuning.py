"""Gradient ascent of the spill's SDF through the differentiable simulator.

``ascend_sdf`` is the one loop: Adam on a controller's parameters, maximising the mean
SDF of closed-loop spills, keeping the best iterate. It tunes the PID gains (on the scaled
gains ``gain / GAIN_SCALES``) and the PID+R baseline on a fixed set of tuning spills
(``Purpose.TUNE``, never the held-out evaluation spills) over every setting seed, one gain
set for all settings as one SRS regulator must; ``agents.bptt`` uses it to train an actor.

Every controller here is linear in its features, so the objective and its gradient come
from the compiled loop of ``task.linear_loop`` (an order of magnitude faster than autograd
through ``run_closed_loop``: docs/performance.md); ``mean_sdf_of_gains`` keeps the autograd
path.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.controllers.pid import GAIN_SCALES, PidController, PidGains
from mu2e_ablate.sim import Disturbance, Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import Controller, run_closed_loop
from mu2e_ablate.task.features import FEATURE_SCALES, ResonatorBank
from mu2e_ablate.task.linear_loop import LinearLoop

MeanSdf = Callable[[Disturbance], torch.Tensor]
"""Mean SDF of a batch of spills as a scalar tensor, differentiable w.r.t. the parameters."""

PID_FEATURES = ("P", "I", "D")
"""The PID as a linear controller: a = K_P P + K_I INTEGRAL_SCALE (I / INTEGRAL_SCALE) + K_D D."""


@dataclass
class TuningResult:
    gains: PidGains
    start_sdf: float
    tuned_sdf: float
    history: list[float]


def mean_sdf_of_gains(
    model: ReducedSpillModel, disturbance: Disturbance, gains: torch.Tensor
) -> torch.Tensor:
    """Mean SDF of the batch under a PID with ``gains`` (K_P, K_I, K_D), differentiable."""
    return closed_loop_mean_sdf(model, lambda: PidController(gains))(disturbance)


def pid_mean_sdf(loop: LinearLoop, disturbance: Disturbance, gains: torch.Tensor) -> torch.Tensor:
    """Mean SDF of the batch under a PID with ``gains`` (K_P, K_I, K_D), differentiable, by
    the compiled ``loop`` over ``PID_FEATURES``: the PID's weights on the scaled features are
    (K_P, K_I INTEGRAL_SCALE, K_D), with no bias."""
    scales = torch.tensor([FEATURE_SCALES[f] for f in PID_FEATURES], dtype=gains.dtype)
    return loop.mean_sdf(disturbance, gains * scales, torch.zeros((), dtype=gains.dtype))


def closed_loop_mean_sdf(
    model: ReducedSpillModel, make_controller: Callable[[], Controller]
) -> MeanSdf:
    """The objective by autograd through ``run_closed_loop`` under ``make_controller()``
    (built per batch from the current parameters): for actors that are not linear."""

    def mean_sdf(disturbance: Disturbance) -> torch.Tensor:
        trace = run_closed_loop(model, disturbance, make_controller())
        return trace.sdf(model.cfg.fill_bins).mean()

    return mean_sdf


def tune_linear_gradient(
    sim_cfg: SimConfig,
    feature_names: Sequence[str],
    resonators: ResonatorBank | None,
    start_weights: Sequence[float],
    setting_seeds: Sequence[int],
    episodes_per_seed: int,
    iterations: int,
    lr: float,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[list[float], float, float, float]:
    """Adam ascent of the mean tuning-set SDF of a linear controller (w, b) over every
    setting seed; returns (best weights, best bias, start SDF, best SDF)."""
    model = ReducedSpillModel(sim_cfg)
    episodes = [
        Episode(s, Purpose.TUNE, i) for s in setting_seeds for i in range(episodes_per_seed)
    ]
    disturbance = draw_disturbance(sim_cfg, episodes)
    weights = torch.tensor(list(start_weights), dtype=model.dtype, requires_grad=True)
    bias = torch.zeros((), dtype=model.dtype, requires_grad=True)
    loop = LinearLoop(model, feature_names, resonators)
    best, history = ascend_sdf(
        lambda it: disturbance,
        [weights, bias],
        lambda batch: loop.mean_sdf(batch, weights, bias),
        iterations,
        lr,
        progress,
        lr_decay=True,
    )
    return [float(w) for w in best[0]], float(best[1]), history[0], max(history)


def ascend_sdf(
    batches: Callable[[int], Disturbance],
    params: Sequence[torch.Tensor],
    mean_sdf: MeanSdf,
    iterations: int,
    lr: float,
    progress: Callable[[int, float], None] | None = None,
    grad_clip: float | None = None,
    lr_decay: bool = False,
    warmup: int = 0,
    lr_factor: Callable[[int], float] | None = None,
    stop: Callable[[], bool] | None = None,
) -> tuple[list[torch.Tensor], list[float]]:
    """Adam ascent of ``mean_sdf(batches(it))`` with respect to ``params``.

    Args:
        batches: disturbance of iteration ``it`` (a fixed one, or fresh spills each time).
        mean_sdf: the objective of a batch under the current ``params`` (``LinearLoop.mean_sdf``
            for a linear actor, ``closed_loop_mean_sdf`` for any other).
        grad_clip: largest gradient norm of a step (None: no clipping).
        lr_decay: cosine decay of the learning rate to 0 over the iterations.
        warmup: iterations over which the learning rate first rises linearly to ``lr``
            (with ``lr_decay``): Adam's first steps are ~lr per parameter whatever the
            gradient, which at a large lr can throw a PID-started loop into ringing.
        lr_factor: instead of ``lr_decay``, the learning rate of step ``k`` as a factor of
            ``lr`` (read anew at every step, so it may follow the ascent).
        stop: asked after each ``progress``; True ends the ascent there (``iterations`` is
            then a ceiling on the steps, not their number).

    Returns:
        (the best iterate's parameter values, objective per iteration); the best is taken
        on the objective of its own batch.
    """
    optimiser = torch.optim.Adam(list(params), lr=lr)
    schedule: torch.optim.lr_scheduler.LRScheduler | None = None
    if lr_factor is not None:
        schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lr_factor)
    elif lr_decay and warmup > 0:
        span = max(iterations, 1)
        schedule = torch.optim.lr_scheduler.LambdaLR(
            optimiser,
            lambda k: min(1.0, (k + 1) / warmup) * 0.5 * (1.0 + math.cos(math.pi * k / span)),
        )
    elif lr_decay:
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(iterations, 1))
    history: list[float] = []
    best_sdf, best = -math.inf, [p.detach().clone() for p in params]
    for it in range(iterations + 1):
        optimiser.zero_grad()
        objective = mean_sdf(batches(it))
        value = float(objective.detach())
        history.append(value)
        if value > best_sdf:
            best_sdf, best = value, [p.detach().clone() for p in params]
        if progress is not None:
            progress(it, value)
        if it == iterations or (stop is not None and stop()):
            break
        (-objective).backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(list(params), grad_clip)
        optimiser.step()
        if schedule is not None:
            schedule.step()
    return best, history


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
    episodes = [
        Episode(s, Purpose.TUNE, i) for s in setting_seeds for i in range(episodes_per_seed)
    ]
    disturbance = draw_disturbance(sim_cfg, episodes)
    scales = torch.tensor([GAIN_SCALES[k] for k in ("kp", "ki", "kd")], dtype=model.dtype)
    theta = (start.as_tensor(model.dtype) / scales).clone().requires_grad_(True)
    # Adam works on theta = gain / scale, so it sees order-1 numbers.
    loop = LinearLoop(model, PID_FEATURES)
    best, history = ascend_sdf(
        lambda it: disturbance,
        [theta],
        lambda batch: pid_mean_sdf(loop, batch, theta * scales),
        iterations,
        lr,
        progress,
    )
    best_theta, best_sdf = best[0], max(history)
    return TuningResult(PidGains.from_tensor(best_theta * scales), history[0], best_sdf, history)
