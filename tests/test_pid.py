"""The gradient-tuned PID beats the unregulated spill on held-out spills of every setting."""

from __future__ import annotations

import numpy as np

from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.controllers.gains import gains_path, read_gains, tuned_gains
from mu2e_ablate.controllers.pid import PidController
from mu2e_ablate.task.closed_loop import unregulated
from mu2e_ablate.task.evaluate import heldout_sdf


def test_tuned_pid_beats_noise_on_every_setting_seed(tmp_path):
    _, run = compose_run(
        [f"results_dir={tmp_path}", "pid.tune_iterations=25", "pid.tune_episodes=4"]
    )
    gains = tuned_gains(run, show_progress=False)
    stored, meta = read_gains(gains_path(run))
    assert stored == gains and meta["tuning_sdf"] > meta["tuning_sdf_start"]
    noise = heldout_sdf(run.sim, range(9), 16, unregulated).mean(axis=1)
    pid = heldout_sdf(run.sim, range(9), 16, PidController(gains)).mean(axis=1)
    assert np.all(pid > noise), (pid, noise)


def test_pid_output_is_the_discrete_pid_formula():
    import torch

    from mu2e_ablate.task import features as feat

    state = feat.initial_features(2, torch.float64)
    for x in ([1.2, 0.9], [0.8, 1.1], [1.05, 1.0]):
        state = feat.observe(state, torch.tensor(x, dtype=torch.float64), fill_bins=0)
    from mu2e_ablate.controllers.pid import PidGains

    a = PidController(PidGains(0.1, 0.02, 0.3))(state)
    e = np.array([[0.2, -0.1], [-0.2, 0.1], [0.05, 0.0]])
    want = 0.1 * e[-1] + 0.02 * e.sum(0) + 0.3 * (e[-1] - e[-2])
    assert np.allclose(a.numpy(), want)
