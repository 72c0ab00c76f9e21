"""RL agents: actor structure, PID initialisation, save/load, runs and their records."""

from __future__ import annotations

import json
import tempfile

import numpy as np
import pytest
import torch
from budgets import tiny_run
from stable_baselines3 import PPO, SAC

from mu2e_ablate.agents.algorithms import build_model
from mu2e_ablate.agents.controller import PolicyController
from mu2e_ablate.agents.policies import mean_layer
from mu2e_ablate.agents.training import make_training_env
from mu2e_ablate.controllers.gains import tuned_gains
from mu2e_ablate.controllers.pid import PidController
from mu2e_ablate.errors import RunFailed
from mu2e_ablate.experiment.records import REQUIRED_KEYS, read_record, run_dir
from mu2e_ablate.experiment.run import execute
from mu2e_ablate.sim import ReducedSpillModel
from mu2e_ablate.task import features as feat

EXPERIMENTS = ["ema01", "nn", "ema09", "sum", "no_act", "cd_over1", "sac", "headline"]


def model_of(run):
    return build_model(run, make_training_env(run), tuned_gains(run, show_progress=False))


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_neuralized_pid_actor_is_one_linear_layer(tmp_path, pid_results, algo):
    model = model_of(tiny_run(tmp_path, pid_results, f"algo={algo}", "policy=pid"))
    policy = model.policy
    if algo == "ppo":
        mean_path = [policy.mlp_extractor.policy_net, policy.action_net]
    else:
        mean_path = [policy.actor.latent_pi, policy.actor.mu]
    linears = [m for part in mean_path for m in part.modules() if isinstance(m, torch.nn.Linear)]
    assert linears == [mean_layer(policy)]
    assert mean_layer(policy).in_features == 4 and mean_layer(policy).out_features == 1


# PPO's actor is the PID's linear layer (float32 rounding: 4e-9 measured). SAC squashes it:
# a = tanh(K . f + b), off the PID by ~|a|^3 / 3, measured at most 7.5e-5 on these spills
# (|a| <= 0.055); the tolerance is ~2.7x that, and the tanh of the PID's command is checked
# to float32 precision besides.
@pytest.mark.parametrize("algo, atol", [("ppo", 1e-6), ("sac", 2e-4)])
def test_pid_initialised_actor_acts_like_the_pid(tmp_path, pid_results, algo, atol):
    run = tiny_run(tmp_path, pid_results, f"algo={algo}", "policy=pid", "policy.init=pid")
    gains = tuned_gains(run, show_progress=False)
    agent = PolicyController(model_of(run).policy, run.state.features)
    pid = PidController(gains)
    sim = ReducedSpillModel(run.sim)
    from mu2e_ablate.sim import Episode, draw_disturbance
    from mu2e_ablate.sim.seeding import Purpose

    dist = draw_disturbance(run.sim, [Episode(0, Purpose.EVAL, i) for i in range(4)])
    state = sim.initial_state(dist)
    fs = feat.initial_features(4)
    compared = 0
    for _ in range(40):
        a_pid = torch.clamp(pid(fs), -1, 1)
        a_agent = agent(fs)
        assert torch.allclose(a_agent.float(), a_pid.float(), atol=atol), (a_agent, a_pid)
        if algo == "sac":
            squashed = torch.tanh(pid(fs).double())
            assert torch.allclose(a_agent.double(), squashed, atol=1e-7), (a_agent, squashed)
        compared += int((a_pid.abs() > 1e-4).sum())
        fs = feat.act(fs, a_pid)
        state, _, obs = sim.step(state, a_pid, dist)
        fs = feat.observe(fs, obs, run.sim.fill_bins)
    assert compared > 50  # the comparison covered non-trivial actions


@pytest.mark.parametrize("algo", ["ppo", "sac"])
@pytest.mark.parametrize("policy", ["pid", "nn"])
def test_save_load_round_trip(tmp_path, pid_results, algo, policy):
    run = tiny_run(tmp_path, pid_results, f"algo={algo}", f"policy={policy}")
    model = model_of(run)
    model.save(tmp_path / "m.zip")
    loaded = (PPO if algo == "ppo" else SAC).load(tmp_path / "m.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(16, 4)).astype(np.float32)
    assert type(loaded.policy) is type(model.policy)
    np.testing.assert_allclose(
        loaded.predict(obs, deterministic=True)[0],
        model.predict(obs, deterministic=True)[0],
        atol=1e-7,
    )


@pytest.mark.slow
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_each_experiment_writes_a_valid_record(tmp_path, pid_results, experiment, monkeypatch):
    run = tiny_run(tmp_path, pid_results, f"experiment={experiment}", "seed=1")
    system_temp = tmp_path / "system_temp"  # what tempfile.gettempdir() names during the run
    system_temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_temp))
    record = execute(run)
    # nothing outside the run's directory: SB3's default logger makes an SB3-<time> dir there
    assert list(system_temp.iterdir()) == []
    directory = run_dir(run)
    stored = read_record(directory / "record.json")
    assert stored["status"] == "done" and all(k in stored for k in REQUIRED_KEYS)
    assert stored == record
    assert (directory / "model.zip").is_file() and (directory / "config.yaml").is_file()
    curve = (directory / "curve.csv").read_text().splitlines()
    assert curve[0] == "timesteps,eval_sdf" and len(curve) >= 3
    assert (
        0 < record["sdf_agent"] <= 1 and 0 < record["sdf_pid"] <= 1 and 0 < record["sdf_noise"] <= 1
    )
    assert record["vs_pid"] == pytest.approx(
        100 * (record["sdf_agent"] - record["sdf_pid"]) / record["sdf_pid"]
    )
    assert record["vs_noise"] == pytest.approx(
        100 * (record["sdf_agent"] - record["sdf_noise"]) / record["sdf_noise"]
    )
    assert record["timesteps"] >= 3440 and record["versions"]["torch"].startswith("2.13.0")
    # a rerun returns the done record without training
    again = execute(run)
    assert again["skipped"] and again["sdf_agent"] == record["sdf_agent"]


def test_same_config_same_seed_same_result(tmp_path, pid_results):
    results = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        run = tiny_run(tmp_path / name, pid_results, "experiment=headline", "seed=2")
        results.append(execute(run))
    for key in ("sdf_agent", "sdf_pid", "sdf_noise"):
        assert results[0][key] == results[1][key]
    assert results[0]["run_id"] == results[1]["run_id"]  # results_dir is not part of the identity


def test_nan_in_observations_stops_the_run_and_leaves_no_done_record(
    tmp_path, pid_results, monkeypatch
):
    run = tiny_run(tmp_path, pid_results, "experiment=headline")
    from mu2e_ablate.experiment.ceilings import ceiling_config
    from mu2e_ablate.task.compiled_spills import CompiledSpills

    execute(ceiling_config(run))  # the run's ceiling first, unpoisoned: the RL run is under test
    original = CompiledSpills.step  # what the training env steps (the compiled kernel)
    poisoned_steps = []

    def poisoned(self, command):
        out = original(self, command)
        if self.step_index == 101:  # the observation after step 100
            out.observation[0, 0] = float("nan")
            poisoned_steps.append(self.step_index)
        return out

    monkeypatch.setattr(CompiledSpills, "step", poisoned)
    # The training task's message (an evaluating controller's names the values after a colon)
    with pytest.raises(RunFailed, match="NonFiniteError: non-finite observation at step 100$"):
        execute(run)
    assert poisoned_steps  # the poison was reached, in training: the model was never saved
    assert not (run_dir(run) / "model.zip").exists()
    record = json.loads((run_dir(run) / "record.json").read_text())
    assert record["status"] == "failed" and "non-finite observation" in record["error"]
