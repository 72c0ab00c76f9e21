"""Held-out evaluation: SDF of controllers on the same spills of each setting seed."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim import Episode, draw_disturbance, make_model
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import Controller, SpillTrace, run_closed_loop


def heldout_episodes(setting_seeds: Sequence[int], episodes: int) -> list[Episode]:
    """The held-out evaluation spills: ``episodes`` per setting, seed-major order."""
    return [Episode(s, Purpose.EVAL, i) for s in setting_seeds for i in range(episodes)]


@torch.no_grad()
def simulate(sim: SimConfig, episodes: Sequence[Episode], controller: Controller) -> SpillTrace:
    """Closed-loop traces of ``episodes`` under ``controller`` (no gradients)."""
    model = make_model(sim)
    return run_closed_loop(model, draw_disturbance(sim, episodes), controller)


@torch.no_grad()
def heldout_sdfs(
    sim: SimConfig,
    setting_seeds: Sequence[int],
    episodes: int,
    controllers: Mapping[str, Controller],
) -> dict[str, np.ndarray]:
    """SDF per held-out spill of each controller on the same spills, each of shape
    (len(setting_seeds), episodes); the disturbance is drawn once for all of them."""
    model = make_model(sim)
    disturbance = draw_disturbance(sim, heldout_episodes(setting_seeds, episodes))
    shape = (len(setting_seeds), episodes)
    return {
        name: run_closed_loop(model, disturbance, controller)
        .sdf(sim.fill_bins)
        .double()
        .numpy()
        .reshape(shape)
        for name, controller in controllers.items()
    }


def heldout_sdf(
    sim: SimConfig, setting_seeds: Sequence[int], episodes: int, controller: Controller
) -> np.ndarray:
    """SDF per held-out spill, shape (len(setting_seeds), episodes)."""
    return heldout_sdfs(sim, setting_seeds, episodes, {"controller": controller})["controller"]
