"""Autograd through the closed loop agrees with finite differences."""

from __future__ import annotations

import torch

from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.controllers.tuning import mean_sdf_of_gains
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose


def test_autograd_gradient_of_sdf_wrt_kp_matches_central_difference():
    cfg = load_sim_config("mu2e", dtype="float64")
    model = ReducedSpillModel(cfg)
    dist = draw_disturbance(
        cfg, [Episode(s, Purpose.TUNE, 0) for s in range(9)], dtype=torch.float64
    )
    # Untuned gains (SDF ~0.73 vs ~0.79 tuned), where the closed loop is well damped; with
    # K_P ~ 0.05 the loop rings and the objective is jagged on the 1e-5 scale.
    gains = torch.tensor([0.0, 0.01, 0.0], dtype=torch.float64, requires_grad=True)
    mean_sdf_of_gains(model, dist, gains).backward()
    autograd = float(gains.grad[0])
    step = 1e-6
    with torch.no_grad():
        plus = float(
            mean_sdf_of_gains(
                model, dist, gains + torch.tensor([step, 0.0, 0.0], dtype=torch.float64)
            )
        )
        minus = float(
            mean_sdf_of_gains(
                model, dist, gains - torch.tensor([step, 0.0, 0.0], dtype=torch.float64)
            )
        )
    central = (plus - minus) / (2 * step)
    assert abs(autograd) > 1e-3  # the test means something only if the gradient is not ~0
    assert abs(autograd - central) / abs(central) < 1e-2, (autograd, central)
