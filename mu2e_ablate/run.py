"""One run of the configured job."""

from __future__ import annotations

import torch

from mu2e_ablate.closed_loop import unregulated
from mu2e_ablate.config import RunConfig
from mu2e_ablate.controllers.baseline import tuned_gains
from mu2e_ablate.controllers.pid import PidController
from mu2e_ablate.evaluate import heldout_sdf
from mu2e_ablate.metrics import vs_noise


def run(cfg: RunConfig) -> float:
    """Evaluate noise and the tuned PID on the held-out spills of setting ``cfg.seed``.

    Returns the PID's mean held-out SDF.
    """
    torch.set_num_threads(1)
    gains = tuned_gains(cfg)
    noise = float(heldout_sdf(cfg.sim, [cfg.seed], cfg.eval.episodes, unregulated).mean())
    pid = float(heldout_sdf(cfg.sim, [cfg.seed], cfg.eval.episodes, PidController(gains)).mean())
    print(
        f"seed {cfg.seed} [{cfg.sim.name}]: SDF noise {noise:.3f}, PID {pid:.3f} "
        f"(vs_noise {vs_noise(pid, noise):+.1f} %), {cfg.eval.episodes} held-out spills"
    )
    return pid
