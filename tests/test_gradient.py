"""Autograd through the closed loop agrees with finite differences, and the compiled
linear loop agrees with autograd."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mu2e_ablate.config.presets import load_sim_config, resolve_state
from mu2e_ablate.controllers.linear import LinearController
from mu2e_ablate.controllers.tuning import PID_FEATURES, mean_sdf_of_gains, pid_mean_sdf
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import run_closed_loop
from mu2e_ablate.task.features import feature_columns, resonator_bank
from mu2e_ablate.task.linear_loop import LinearLoop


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


@pytest.mark.parametrize(
    ("features", "latency", "fill_bins", "bias"),
    [
        (["P", "I", "D", "Act", "Res"], 1, 5, 0.003),
        (["Res", "P", "CD", "Over1", "I"], 1, 0, 0.003),
        (["P", "CD", "Over1"], 1, 5, 0.003),
        (["P", "I", "D", "Act"], 0, 5, 0.003),
        (["P", "I", "Act"], 3, 5, 0.003),
        # The clip saturates early in the spill (a > 1 there): its zero-gradient branch.
        (["P", "I", "D"], 1, 5, 1.2),
    ],
)
def test_compiled_linear_loop_matches_autograd_through_the_torch_loop(
    features, latency, fill_bins, bias
):
    """Value and d SDF / d(w, b) of the compiled loop equal autograd's through
    ``run_closed_loop`` in float64, over every feature kind and order, latency 0, 1 and 3,
    no fill-up, and a saturated command."""
    cfg = load_sim_config("mu2e", dtype="float64", latency_steps=latency, fill_bins=fill_bins)
    model = ReducedSpillModel(cfg)
    dist = draw_disturbance(cfg, [Episode(s, Purpose.TRAIN, 0) for s in (0, 3, 8)])
    bank = resonator_bank(resolve_state("pid_act_res"), cfg) if "Res" in features else None
    # A PID-like start (SDF ~0.73) plus small weights on every other column.
    pid_like = {"P": 0.01, "I": 0.05, "D": 0.01, "CD": 0.01}
    columns = feature_columns(features, bank)
    start = [pid_like.get(c, 0.002 * (-1) ** k) for k, c in enumerate(columns)]
    grads = []
    values = []
    for engine in ("autograd", "compiled"):
        w = torch.tensor(start, dtype=torch.float64, requires_grad=True)
        b = torch.tensor(bias, dtype=torch.float64, requires_grad=True)
        if engine == "autograd":
            trace = run_closed_loop(model, dist, LinearController(w, b, features, bank))
            value = trace.sdf(cfg.fill_bins).mean()
            saturated = float(trace.command.detach().abs().max()) == 1.0
            assert saturated == (bias > 1.0)
        else:
            value = LinearLoop(model, features, bank).mean_sdf(dist, w, b)
        value.backward()
        values.append(float(value.detach()))
        grads.append(torch.cat([w.grad, b.grad.reshape(1)]))
    assert 0.4 < values[0] < 1.0
    assert values[1] == pytest.approx(values[0], rel=1e-12)
    assert float(grads[0].norm()) > 1e-3  # a gradient that could disagree
    assert torch.allclose(grads[1], grads[0], rtol=1e-8, atol=1e-12), (grads[0], grads[1])


def test_compiled_linear_loop_refuses_weights_of_the_wrong_size():
    cfg = load_sim_config("mu2e")
    loop = LinearLoop(ReducedSpillModel(cfg), ["P", "I", "D"])
    dist = draw_disturbance(cfg, [Episode(0, Purpose.TRAIN, 0)])
    with pytest.raises(ValueError, match=r"expected \(3,\)"):
        loop.sdf_and_gradient(dist, torch.zeros(4).numpy(), 0.0)


def test_pid_through_the_compiled_loop_is_the_pid_controller():
    """``pid_mean_sdf`` (PID tuning's objective) maps (K_P, K_I, K_D) to the linear weights
    so that value and gradient are those of ``PidController`` through the torch loop."""
    cfg = load_sim_config("mu2e", dtype="float64")
    model = ReducedSpillModel(cfg)
    dist = draw_disturbance(cfg, [Episode(s, Purpose.TUNE, 0) for s in (1, 5)])
    results = []
    for engine in ("torch", "compiled"):
        gains = torch.tensor([0.004, 0.012, 0.006], dtype=torch.float64, requires_grad=True)
        if engine == "torch":
            value = mean_sdf_of_gains(model, dist, gains)
        else:
            value = pid_mean_sdf(LinearLoop(model, PID_FEATURES), dist, gains)
        value.backward()
        results.append((float(value.detach()), gains.grad.clone()))
    assert results[1][0] == pytest.approx(results[0][0], rel=1e-12)
    assert float(results[0][1].abs().min()) > 1e-4  # each gain moves the SDF
    assert torch.allclose(results[1][1], results[0][1], rtol=1e-8)


def test_compiled_loop_refuses_another_model_and_a_batch_of_another_length():
    cfg = load_sim_config("mu2e")

    class Variant(ReducedSpillModel):
        pass

    with pytest.raises(TypeError, match="reduced model only"):
        LinearLoop(Variant(cfg), PID_FEATURES)
    loop = LinearLoop(ReducedSpillModel(cfg), PID_FEATURES)
    dist = draw_disturbance(cfg, [Episode(0, Purpose.TRAIN, 0)])
    short = dataclasses.replace(dist, monitor_noise=dist.monitor_noise[:, :400])
    with pytest.raises(ValueError, match="disturbance of 400 steps"):
        loop.sdf_and_gradient(short, np.zeros(3), 0.0)
    with pytest.raises(FloatingPointError, match="non-finite linear actor"):
        loop.sdf_and_gradient(dist, np.array([np.nan, 0.0, 0.0]), 0.0)


class _MlpController:
    """A float64 tanh MLP on the scaled features, as a ``run_closed_loop`` controller."""

    def __init__(self, mlp: torch.nn.Module, features: list[str], bank) -> None:
        self.mlp, self.features, self.resonators = mlp, features, bank

    def __call__(self, state):
        from mu2e_ablate.task.features import feature_vector

        return self.mlp(feature_vector(state, self.features)).reshape(-1)


@pytest.mark.parametrize(
    ("features", "latency", "fill_bins", "bias"),
    [
        (["P", "I", "D", "Act", "Res"], 1, 5, 0.0),
        (["Res", "P", "CD", "Over1", "I"], 1, 0, 0.0),
        (["P", "I", "D", "Act"], 0, 5, 0.0),
        (["P", "I", "Act"], 3, 5, 0.0),
        # The clip saturates early in the spill: its zero-gradient branch.
        (["P", "I", "D"], 1, 5, 1.0),
    ],
)
def test_compiled_actor_loop_matches_autograd_through_the_torch_loop(
    features, latency, fill_bins, bias
):
    """The reverse-mode loop of an MLP (``ActorLoop``): value and gradient with respect to
    every weight equal autograd's through ``run_closed_loop`` in float64, over every feature
    kind and order, latency 0, 1 and 3, no fill-up, and a saturated command."""
    from mu2e_ablate.task.actor_loop import ActorLoop

    cfg = load_sim_config("mu2e", dtype="float64", latency_steps=latency, fill_bins=fill_bins)
    model = ReducedSpillModel(cfg)
    dist = draw_disturbance(cfg, [Episode(s, Purpose.TRAIN, 0) for s in (0, 3, 8)])
    bank = resonator_bank(resolve_state("pid_act_res"), cfg) if "Res" in features else None
    n_in = len(feature_columns(features, bank))
    values, grads = [], []
    for engine in ("autograd", "compiled"):
        torch.manual_seed(0)
        mlp = torch.nn.Sequential(
            torch.nn.Linear(n_in, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)
        ).double()
        with torch.no_grad():
            mlp[2].weight.mul_(0.05)  # a gentle actor (SDF ~0.7), not a ringing one
            mlp[2].bias.fill_(bias)
        if engine == "autograd":
            trace = run_closed_loop(model, dist, _MlpController(mlp, features, bank))
            value = trace.sdf(cfg.fill_bins).mean()
            saturated = float(trace.command.detach().abs().max()) == 1.0
            assert saturated == (bias > 0.5)
        else:
            loop = ActorLoop(model, features, bank, input_dtype=torch.float64)
            value = loop.mean_sdf(dist, mlp)
        value.backward()
        values.append(float(value.detach()))
        grads.append(torch.cat([p.grad.reshape(-1) for p in mlp.parameters()]))
    assert 0.4 < values[0] < 1.0
    assert values[1] == pytest.approx(values[0], rel=1e-12)
    assert float(grads[0].norm()) > 1e-3  # a gradient that could disagree
    assert torch.allclose(grads[1], grads[0], rtol=1e-7, atol=1e-12), (
        (grads[0] - grads[1]).abs().max()
    )
