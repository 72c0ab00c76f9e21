"""The agents' per-step networks as ONNX (issue 27, item 3; issue 35): onnxruntime equals the
agent to 1e-6 on the features of a real rollout, the clip stays outside the graph, a changed
weight is caught, the file is written atomically; every MLP actor (PPO's, SAC's and TQC's
squashed, ARS's, SBX's) is the agent's own deterministic action; hls4ml's C simulation where
the extra is installed."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import onnx
import pytest
import torch
from budgets import TINY

from mu2e_ablate.agents.algorithms import build_model
from mu2e_ablate.agents.controller import deterministic_action
from mu2e_ablate.agents.training import make_training_env
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.deploy.onnx_policy import (
    export_policy_onnx,
    max_onnx_error,
    onnx_actions,
)

TOLERANCE = 1e-6  # issue 27's target, in units of the normalised command


@pytest.fixture(scope="module")
def nn_row(tmp_path_factory):
    """(policy, features): an untrained PPO with the nn row's MLP, and the scaled features
    (float32) it saw over one whole spill of each of the training env's spills."""
    root = tmp_path_factory.mktemp("nn")
    _, run = compose_run(["experiment=nn", f"results_dir={root}", *TINY, "seed=0"])
    env = make_training_env(run)
    model = build_model(run, env, None)
    obs, rows = env.reset(), []
    with torch.no_grad():
        while True:
            rows.append(obs)
            action = deterministic_action(model.policy, torch.from_numpy(obs)).numpy()
            obs, _, done, _ = env.step(np.clip(action, -1.0, 1.0))  # the env's clip, outside
            if done.all():
                break
    features = np.concatenate(rows)
    assert features.dtype == np.float32 and features.shape[1] == len(run.state.features) == 4
    return model.policy, features


def clone(policy):
    """An independent copy of ``policy``, rebuilt as SB3's load does (a deepcopy refuses gSDE's
    non-leaf exploration matrix)."""
    twin = type(policy)(**policy._get_constructor_parameters())
    twin.load_state_dict(policy.state_dict())
    return twin


@pytest.fixture(scope="module")
def exported(nn_row, tmp_path_factory):
    policy, features = nn_row
    path = tmp_path_factory.mktemp("onnx") / "policy.onnx"
    export_policy_onnx(policy, features.shape[1], path)
    return path


def test_the_graph_is_valid_onnx_of_one_dynamic_batch_axis(exported):
    model = onnx.load(exported)
    onnx.checker.check_model(model, full_check=True)
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [17]
    (inp,), (out,) = model.graph.input, model.graph.output
    assert (inp.name, out.name) == ("features", "action")
    for value, width in ((inp, 4), (out, 1)):
        assert value.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
        batch, n = value.type.tensor_type.shape.dim
        assert batch.dim_param and not batch.dim_value and n.dim_value == width
    assert "Clip" not in {node.op_type for node in model.graph.node}


def test_onnxruntime_equals_torch_on_a_rollouts_features(nn_row, exported):
    policy, features = nn_row
    assert len(features) > 3000  # 8 spills of ~430 steps
    assert max_onnx_error(policy, exported, features) <= TOLERANCE
    # features well beyond the rollout's scale (the tanh units saturate), and one row alone
    wide = np.random.default_rng(0).normal(0.0, 10 * features.std(axis=0), (4096, 4))
    assert max_onnx_error(policy, exported, wide) <= TOLERANCE
    one = onnx_actions(exported, features[:1])
    assert one.shape == (1, 1) and one.dtype == np.float32


def test_the_clip_stays_outside_the_graph(nn_row, tmp_path):
    """A policy whose mean action is beyond [-1, 1]: the graph returns it unclipped, as torch."""
    policy, features = nn_row
    beyond = clone(policy)
    with torch.no_grad():
        beyond.action_net.bias.fill_(-1.5)  # a shift, so that no rounding is amplified
    path = tmp_path / "beyond.onnx"
    export_policy_onnx(beyond, features.shape[1], path)
    actions = onnx_actions(path, features)
    assert actions.max() < -1.4
    assert max_onnx_error(beyond, path, features) <= TOLERANCE


def test_a_weight_changed_after_the_export_is_caught(nn_row, tmp_path):
    policy, features = nn_row
    changed = clone(policy)
    path = tmp_path / "policy.onnx"
    export_policy_onnx(changed, features.shape[1], path)
    assert max_onnx_error(changed, path, features) <= TOLERANCE
    with torch.no_grad():
        changed.action_net.weight[0, 0] += 0.01  # the graph keeps the exported value
    assert max_onnx_error(changed, path, features) > TOLERANCE


def test_the_export_replaces_a_file_whole_and_a_refused_one_writes_nothing(nn_row, tmp_path):
    policy, features = nn_row
    path = tmp_path / "out" / "policy.onnx"
    path.parent.mkdir()
    path.write_bytes(b"old")
    export_policy_onnx(policy, 4, path, opset=14)
    assert max_onnx_error(policy, path, features) <= TOLERANCE
    assert [p.name for p in path.parent.iterdir()] == ["policy.onnx"]  # no temp, no .data
    before = path.read_bytes()
    with pytest.raises(ValueError, match="opset=13 is too old: accepted 14 or later"):
        export_policy_onnx(policy, 4, path, opset=13)
    with pytest.raises(ValueError, match=r"n_features=5 is not the policy's: accepted \(4,\)"):
        export_policy_onnx(policy, 5, path)
    with pytest.raises(
        TypeError, match="takes a PPO, TRPO, BPTT, SAC, TQC or ARS policy, not Linear"
    ):
        export_policy_onnx(torch.nn.Linear(4, 1), 4, path)  # type: ignore[arg-type]
    assert path.read_bytes() == before and len(list(path.parent.iterdir())) == 1


# ------------------------------------------------------------------ hls4ml (an optional extra)


def test_hls_error_without_hls4ml_says_in_one_line_how_to_install_it(nn_row, monkeypatch):
    from mu2e_ablate.deploy.hls_policy import hls_error

    monkeypatch.setitem(sys.modules, "hls4ml", None)  # import hls4ml raises ImportError
    policy, features = nn_row
    with pytest.raises(ImportError) as caught:
        hls_error(policy, features[:4])
    message = str(caught.value)
    assert "\n" not in message and "pip install 'hls4ml" in message


def test_hls4ml_c_simulation_follows_torch_and_its_words_are_what_bounds_it(nn_row, tmp_path):
    """hls4ml's bit-accurate C simulation (``compile()``, ``predict()``: g++, no vendor tool)
    of the mean action at the per-layer words; a smaller tanh table (its step is what bounds
    the error: ``hls_policy``) makes it worse, and the project written where asked."""
    if importlib.util.find_spec("hls4ml") is None:
        pytest.skip("hls4ml is not installed (pip install 'hls4ml>=1.3,<2')")
    from mu2e_ablate.deploy.hls_policy import hls_check

    policy, features = nn_row
    chosen = hls_check(policy, features[:430], output_dir=tmp_path / "prj")
    assert (tmp_path / "prj").is_dir()
    assert 0 < chosen.max_abs_error < 0.02 * chosen.max_abs_action  # untrained: tiny actions

    def small_table(config):
        for layer in config["LayerName"].values():
            if "TableSize" in layer:
                layer["TableSize"] = 1024

    coarse = hls_check(policy, features[:430], adjust=small_table)
    assert coarse.max_abs_error > 3 * chosen.max_abs_error


def test_a_sac_actor_of_a_trained_actors_size_meets_the_hls_target(nn_row):
    """SAC's output squash stays out of hls4ml's tanh table (``hls_policy``): with the few-
    percent commands a trained actor gives, the table's input step (4.9e-4) alone would
    exceed 1 % of the largest action."""
    if importlib.util.find_spec("hls4ml") is None:
        pytest.skip("hls4ml is not installed (pip install 'hls4ml>=1.3,<2')")
    from mu2e_ablate.deploy.hls_policy import hls_check
    from mu2e_ablate.deploy.onnx_policy import torch_actions

    _, features = nn_row
    policy = _actor(["algo=sac"])
    with torch.no_grad():  # the mean scaled to commands of 0.04 at most, as trained ones are
        scale = 0.04 / float(np.max(np.abs(torch_actions(policy, features[:430]))))
        (mean,) = [m for m in policy.actor.mu.modules() if isinstance(m, torch.nn.Linear)]
        mean.weight.mul_(scale)
        mean.bias.mul_(scale)
    check = hls_check(policy, features[:430])
    assert check.max_abs_action < 0.05
    assert check.ok, check


@pytest.mark.parametrize(
    "bits,expected", [(0.004, -6), (0.0054, -6), (0.49, 0), (0.5, 1), (1.0, 2), (3.9, 3), (0.0, 1)]
)
def test_integer_bits_hold_the_peak_with_the_sign(bits, expected):
    from mu2e_ablate.deploy.hls_policy import integer_bits

    assert integer_bits(bits) == expected
    if bits > 0:
        assert 2.0 ** (expected - 1) > bits >= 2.0 ** (expected - 2)


# ------------------------------------------- every actor: the network is the agent's own action


def _actor(overrides):
    """An untrained model of ``overrides`` at the tiny budget (its policy)."""
    from budgets import TINY_PPO, TINY_SAC

    budget = TINY_SAC if any(o in ("algo=sac", "algo=tqc") for o in overrides) else TINY_PPO
    if "algo=ars" in overrides:
        budget = TINY
    _, run = compose_run(["experiment=headline", "policy=nn", *overrides, *budget, "seed=0"])
    return build_model(run, make_training_env(run), None).policy


@pytest.mark.parametrize(
    "overrides,last",
    [
        (["algo=sac"], "Tanh"),  # gSDE: Hardtanh(-2, 2) on the mean, then the squash
        (["algo=sac", "policy.sde=false"], "Tanh"),
        (["algo=tqc"], "Tanh"),
        (["algo=ars", "policy.sde=false"], "Tanh"),
        (["algo.backend=sbx"], "Linear"),
        (["algo=sac", "algo.backend=sbx"], "Tanh"),
    ],
)
def test_every_mlp_actor_is_its_agents_deterministic_action_in_onnx(
    nn_row, tmp_path, overrides, last
):
    from mu2e_ablate.deploy.onnx_policy import mean_action_network, torch_actions

    _, features = nn_row
    policy = _actor(overrides)
    network = mean_action_network(policy)
    assert type(network[-1]).__name__ == last
    if "policy.sde=false" not in overrides and "algo=sac" in overrides:
        assert any(isinstance(m, torch.nn.Hardtanh) for m in network)
    path = tmp_path / "policy.onnx"
    export_policy_onnx(policy, features.shape[1], path)
    # the rollout's features, and spread 30 times so that the squash and the clip are reached
    wide = 30 * features[:512]
    # SBX's reference is JAX's float32 (XLA orders the sums otherwise): a few ulps of 0.9
    spread = 4e-6 if "algo.backend=sbx" in overrides else TOLERANCE
    for rows, tolerance in ((features, TOLERANCE), (wide, spread)):
        agent = torch_actions(policy, rows)
        with torch.no_grad():
            ours = network(torch.from_numpy(rows.astype(np.float32))).numpy()
        assert np.max(np.abs(ours - agent)) <= tolerance
        assert max_onnx_error(policy, path, rows) <= tolerance
    if "algo=sac" in overrides or "algo=tqc" in overrides:  # the squash reached indeed
        assert np.max(np.abs(torch_actions(policy, wide))) > 0.5
