"""Held-out evaluation: SDF of controllers on the same spills of each setting seed."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mu2e_ablate.closed_loop import Controller, SpillTrace, run_closed_loop
from mu2e_ablate.config import SimConfig
from mu2e_ablate.seeding import Purpose
from mu2e_ablate.sim import Episode, draw_disturbance, make_model


def heldout_episodes(setting_seeds: Sequence[int], episodes: int) -> list[Episode]:
    """The held-out evaluation spills: ``episodes`` per setting, seed-major order."""
    return [Episode(s, Purpose.EVAL, i) for s in setting_seeds for i in range(episodes)]


@torch.no_grad()
def simulate(sim: SimConfig, episodes: Sequence[Episode], controller: Controller) -> SpillTrace:
    """Closed-loop traces of ``episodes`` under ``controller`` (no gradients)."""
    model = make_model(sim)
    return run_closed_loop(model, draw_disturbance(sim, episodes), controller)


def heldout_sdf(
    sim: SimConfig, setting_seeds: Sequence[int], episodes: int, controller: Controller
) -> np.ndarray:
    """SDF per held-out spill, shape (len(setting_seeds), episodes)."""
    trace = simulate(sim, heldout_episodes(setting_seeds, episodes), controller)
    return trace.sdf(sim.fill_bins).double().numpy().reshape(len(setting_seeds), episodes)
