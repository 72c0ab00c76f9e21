"""The optimiser axis: the algorithm registry, TRPO and ARS end to end, ARS's batched and
paired candidates, the whole-spill SDF reward, and BPTT's stopping rule."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from budgets import TINY, TINY_SAC, tiny_run
from sb3_contrib import TQC
from sb3_contrib.tqc.policies import TQCPolicy

from mu2e_ablate.agents.algorithms import (
    REGISTRY,
    algorithm,
    build_model,
    initial_weights,
    load_agent,
)
from mu2e_ablate.agents.ars import BatchedArs, slot_layout
from mu2e_ablate.agents.bptt import Plateau, train_bptt
from mu2e_ablate.agents.controller import PolicyController
from mu2e_ablate.agents.policies import NeuralizedPid, mean_layer
from mu2e_ablate.agents.training import make_training_env
from mu2e_ablate.cli import main
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.schema import SdfReward, StateConfig, TqcConfig
from mu2e_ablate.controllers.gains import tuned_gains
from mu2e_ablate.controllers.pid import PidController
from mu2e_ablate.envs import Mu2eSpillVecEnv
from mu2e_ablate.experiment.records import record_file
from mu2e_ablate.experiment.run import execute
from mu2e_ablate.report.figures import spill_agent
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import unregulated
from mu2e_ablate.task.evaluate import heldout_sdfs, simulate
from mu2e_ablate.task.features import resonator_bank


def test_the_registry_refuses_an_unknown_algo_and_names_a_schema_without_an_entry():
    with pytest.raises(ConfigError, match="algo='nope' is unknown: accepted one of: ppo, trpo"):
        algorithm("nope")
    # an option whose schema is registered but which has no registry entry says so
    entries = dict(REGISTRY)
    del REGISTRY["trpo"]
    try:
        with pytest.raises(
            ConfigError, match="algo='trpo' is unknown .it has a schema, but no entry"
        ):
            algorithm("trpo")
    finally:  # back in its place: the registry's order is the figures' (monkeypatch's
        REGISTRY.clear()  # delitem would put it back last)
        REGISTRY.update(entries)
    assert list(REGISTRY) == list(entries)


@pytest.mark.parametrize(
    "bad, key",
    [
        (["algo=nope"], "algo=nope is unknown"),
        (["algo=ars", "policy.sde=false", "algo.n_top=9"], "algo.n_top=9 is invalid"),
        (["algo=ars", "policy.sde=false", "algo.delta_std=0"], "algo.delta_std=0.0 is invalid"),
        (["algo=ars", "policy.sde=false", "algo.n_eval_episodes=0"], "algo.n_eval_episodes"),
        (["reward=sdf", "reward.alpha=0.5"], "reward.alpha"),
        (["algo=ars", "policy.sde=true"], "policy.sde=True is invalid"),
        (["algo=trpo", "algo.target_kl=-1"], "algo.target_kl=-1.0 is invalid"),
    ],
)
def test_bad_optimiser_settings_are_one_line_exit_2_and_write_nothing(bad, key, tmp_path, capsys):
    code = main([*bad, f"results_dir={tmp_path / 'r'}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("mu2e-ablate: error: ")
    assert key in err[0] and "accepted" in err[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        ["experiment=trpo_resonator"],
        ["experiment=ars_resonator"],
        ["experiment=ppo_resonator_sdf"],
        ["policy=nn", "algo=ars", "reward=sdf", "policy.sde=false"],  # ARS with the MLP
    ],
    ids=["trpo", "ars", "ppo_sdf", "ars_mlp"],
)
def test_each_new_algorithm_trains_saves_loads_and_draws_its_spill(
    overrides, tmp_path, pid_results
):
    run = tiny_run(tmp_path, pid_results, *overrides, "seed=0")
    record = execute(run)
    assert record["status"] == "done" and record["algo"] == run.algo.name
    assert record["timesteps"] >= run.train.timesteps
    curve = record_file(tmp_path, record, "curve.csv").read_text().splitlines()
    assert curve[0] == "timesteps,eval_sdf" and len(curve) >= 3
    model = load_agent(record, record_file(tmp_path, record, "model.zip"))
    assert isinstance(model, algorithm(run.algo.name).library)
    # the loaded agent is the one that was scored: the same held-out SDF
    bank = resonator_bank(run.state, run.sim)
    agent = PolicyController(model.policy, run.state.features, bank)
    again = heldout_sdfs(run.sim, [0], run.eval.episodes, {"agent": agent})["agent"].mean()
    assert float(again) == pytest.approx(record["sdf_agent"], rel=1e-6)
    written = spill_agent(tmp_path, record, tmp_path / "figures" / "spill")
    assert any(p.suffix == ".png" and p.stat().st_size > 10_000 for p in written)


TINY_TQC = [
    *(a for a in TINY_SAC[len(TINY) :] if not a.startswith("algo.batch_size")),
    "algo.batch_size=64",
    "train.actor_warmup=860",
]
"""SAC's tiny budget (TQC reads SAC's keys) on minibatches of 64 transitions, not 430 (its
~320 updates of 2 x 25 quantile critics are the test's cost; no assertion reads how well they
learn), the actor frozen for the first 860 steps only."""


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["pid", "nn"])
def test_tqc_trains_a_tiny_run_of_either_actor_that_saves_and_loads(policy, tmp_path, pid_results):
    """``algo=tqc`` (sb3-contrib), the fourth SB3 entry: the neuralized PID over its policy
    class (the tuned PID's weights under the actor's tanh before training), whose tiny run of
    ``tqc_resonator`` is trained, recorded, loaded and scored again; or the MLP, which saves
    and loads."""
    run = tiny_run(
        tmp_path, pid_results, "experiment=tqc_resonator", f"policy={policy}", *TINY_TQC, "seed=0"
    )
    assert isinstance(run.algo, TqcConfig) and run.state.name == "pid_act_res"
    gains = tuned_gains(run, show_progress=False)
    model = build_model(run, make_training_env(run), gains)
    assert isinstance(model, TQC) and isinstance(model.policy, TQCPolicy)
    assert model.critic.n_quantiles == run.algo.n_quantiles == 25
    assert len(model.critic.q_networks) == run.algo.n_critics == 2
    assert model.top_quantiles_to_drop_per_net == 2 and model.target_entropy == -4.0
    if policy == "pid":
        assert isinstance(model.policy, NeuralizedPid)
        weights = mean_layer(model.policy).weight.detach().double().reshape(-1)
        want = torch.tensor(initial_weights(run, gains), dtype=torch.float64)
        torch.testing.assert_close(weights, want.to(weights.dtype), rtol=1e-6, atol=1e-7)
    else:  # SB3's MLP actor: it saves and loads as TQC's own policy
        assert not isinstance(model.policy, NeuralizedPid)
        model.save(tmp_path / "m.zip")
        width = model.observation_space.shape[0]
        obs = np.random.default_rng(0).normal(size=(16, width)).astype(np.float32)
        again = TQC.load(tmp_path / "m.zip", device="cpu").predict(obs, deterministic=True)[0]
        np.testing.assert_allclose(again, model.predict(obs, deterministic=True)[0], atol=1e-7)
        return
    record = execute(run)
    assert record["status"] == "done" and record["algo"] == "tqc"
    assert record["timesteps"] >= run.train.timesteps
    curve = record_file(tmp_path, record, "curve.csv").read_text().splitlines()
    assert curve[0] == "timesteps,eval_sdf" and len(curve) >= 3
    zip_path = record_file(tmp_path, record, "model.zip")
    loaded = load_agent(record, zip_path)
    assert isinstance(loaded, TQC) and type(loaded.policy).__name__ == type(model.policy).__name__
    # TQC's own load, in a process that never imported the registry, finds the policy class
    script = (
        f"from sb3_contrib import TQC; print(type(TQC.load({str(zip_path)!r}).policy).__name__)"
    )
    proc = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", script], capture_output=True, text=True
    )
    assert proc.stdout.strip() == "NeuralizedPidTQCPolicy", proc.stderr[-2000:]
    bank = resonator_bank(run.state, run.sim)
    agent = PolicyController(loaded.policy, run.state.features, bank)
    again = heldout_sdfs(run.sim, [0], run.eval.episodes, {"agent": agent})["agent"].mean()
    assert float(again) == pytest.approx(record["sdf_agent"], rel=1e-6)


def test_ars_from_the_pid_with_zero_updates_is_the_pid_and_scores_pairs_on_one_spill(
    tmp_path, pid_results
):
    run = tiny_run(tmp_path, pid_results, "experiment=ars_resonator", "seed=0")
    gains = tuned_gains(run, show_progress=False)
    model = build_model(run, make_training_env(run), gains)
    assert isinstance(model, BatchedArs)
    # the flat copy ARS steps from holds the PID too
    flat = torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach()
    assert torch.equal(model.weights, flat) and float(flat.abs().sum()) > 0
    bank = resonator_bank(run.state, run.sim)
    agent = PolicyController(model.policy, run.state.features, bank)
    scores = heldout_sdfs(run.sim, [0], 4, {"agent": agent, "pid": PidController(gains)})
    np.testing.assert_allclose(scores["agent"], scores["pid"], rtol=1e-6)
    # Every candidate = the PID: each one's return is the SDF of its own spill under the PID,
    # and the two members of a pair share theirs (common spills).
    n_delta = run.algo.n_delta
    candidates = flat.repeat(2 * n_delta, 1)

    class Nothing:
        def on_rollout_start(self):
            pass

        def on_step(self):
            return True

        def on_rollout_end(self):
            pass

    model._setup_learn(total_timesteps=1)  # its episode buffers, as learn() makes them
    returns = model.evaluate_candidates(candidates, Nothing(), None).numpy()
    np.testing.assert_allclose(returns[:n_delta], returns[n_delta:], rtol=1e-6)
    assert len(set(np.round(returns[:n_delta], 6))) == n_delta  # different spills per pair
    episodes = model.env.episodes  # the spills the candidates just regulated
    assert episodes[0::2] == episodes[1::2] and len(set(episodes)) == n_delta
    pid_sdf = simulate(run.sim, episodes, PidController(gains)).sdf(run.sim.fill_bins).numpy()
    per_candidate = np.zeros(2 * n_delta)
    np.add.at(per_candidate, slot_layout(n_delta, 1), pid_sdf)
    np.testing.assert_allclose(returns, per_candidate, rtol=1e-5)


def test_slot_layout_puts_both_members_of_each_pair_on_one_episode():
    layout = slot_layout(n_delta=3, n_eval_episodes=2)
    assert sorted(layout) == sorted(list(range(6)) * 2)
    for k in range(0, len(layout), 2):  # episode_reuse=2: slots 2j, 2j+1 share an episode
        assert abs(int(layout[k]) - int(layout[k + 1])) == 3  # candidates i and i + n_delta


def test_an_episode_of_the_sdf_reward_returns_the_spills_sdf(sim_cfg):
    env = Mu2eSpillVecEnv(sim_cfg, StateConfig(), SdfReward(), setting_seed=2, num_envs=3)
    env.reset()
    total, last = np.zeros(3), None
    for step in range(sim_cfg.n_steps):
        _, rewards, dones, _ = env.step(np.zeros((3, 1), dtype=np.float32))
        if step < sim_cfg.n_steps - 1:
            assert not rewards.any() and not dones.any()
        total += rewards
        last = rewards
    assert last is not None and dones.all()
    episodes = [Episode(2, Purpose.TRAIN, k) for k in range(3)]
    want = simulate(sim_cfg, episodes, unregulated).sdf(sim_cfg.fill_bins).numpy()
    np.testing.assert_allclose(total, want, rtol=1e-6)


def test_the_plateau_rule_halves_the_rate_then_stops():
    plateau = Plateau(patience=2, min_improvement=0.01, reductions=1, warmup=4)
    assert [plateau.factor(k) for k in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    for score in (0.5, 0.6, 0.7):  # progress: nothing changes
        plateau.observe(score)
    assert plateau.scale == 1.0 and not plateau.stopped
    plateau.observe(0.705)  # below min_improvement: not progress
    plateau.observe(0.70)
    assert plateau.scale == 0.5 and not plateau.stopped  # the first plateau halves the rate
    plateau.observe(0.80)  # progress again resets the count
    plateau.observe(0.80)
    assert not plateau.stopped
    plateau.observe(0.80)
    assert plateau.stopped and plateau.factor(10) == 0.5


def test_bptt_stops_when_its_curve_has_converged(tmp_path, pid_results):
    run = tiny_run(
        tmp_path,
        pid_results,
        "experiment=bptt_headline",
        "seed=0",
        "train.bptt_steps=200",
        "algo.curve_every=1",
        "algo.patience=1",
        "algo.lr_reductions=0",
        "algo.min_improvement=1.0",  # nothing counts as progress: stop at the second point
        "algo.start=init",
    )
    result = train_bptt(run, tuned_gains(run, show_progress=False))
    steps = [t // (run.train.bptt_spills * run.sim.n_steps) for t, _ in result.curve]
    assert steps == [0, 1]
    assert result.model.num_timesteps == 1 * run.train.bptt_spills * run.sim.n_steps


def test_bptt_starts_from_the_better_of_the_pid_and_zero_or_ascends_from_both(
    tmp_path, pid_results
):
    """``algo.start``: ``better`` scores both starts on the curve spills and ascends the
    better; ``both`` ascends each on the same spills and keeps the better end; either start's
    ascent is the one-start ascent (``init``), bit for bit."""
    budget = ["experiment=cd_over1", "algo=bptt", "seed=1", "train.bptt_steps=6"]
    budget += ["algo.curve_every=2", "algo.warmup=0"]
    runs = {
        start: tiny_run(tmp_path, pid_results, *budget, f"algo.start={start}")
        for start in ("init", "better", "both")
    }
    gains = tuned_gains(runs["init"], show_progress=False)
    result = {start: train_bptt(run, gains) for start, run in runs.items()}
    zero = train_bptt(
        tiny_run(tmp_path, pid_results, *budget, "algo.start=init", "policy.init=zero"), gains
    )
    one, better, both = (result[k].bptt_starts for k in ("init", "better", "both"))
    assert one is not None and better is not None and both is not None
    assert list(one) == ["pid"] and list(better) == list(both) == ["pid", "zero"]
    # the initial scores: the PID's (the one-start ascent's first point) and zero's
    assert better["pid"]["initial_sdf"] == result["init"].curve[0][1] == one["pid"]["initial_sdf"]
    assert better["zero"]["initial_sdf"] == zero.curve[0][1]
    chosen = max(better, key=lambda k: better[k]["initial_sdf"])
    assert [k for k, v in better.items() if v["ascended"]] == [chosen]
    assert (
        better[chosen]["curve_best_sdf"]
        == (one if chosen == "pid" else zero.bptt_starts)[chosen]["curve_best_sdf"]
    )
    assert result["better"].curve == (result["init"] if chosen == "pid" else zero).curve
    # both: each start's ascent is its one-start ascent; the better end is kept
    assert both["pid"]["curve_best_sdf"] == one["pid"]["curve_best_sdf"]
    assert both["zero"]["curve_best_sdf"] == zero.bptt_starts["zero"]["curve_best_sdf"]
    kept = max(both, key=lambda k: both[k]["curve_best_sdf"])
    assert [k for k, v in both.items() if v["kept"]] == [kept]
    per_step = runs["both"].train.bptt_spills * runs["both"].sim.n_steps
    steps = sum(v["steps"] for v in both.values())
    assert result["both"].model.num_timesteps == steps * per_step
    # zero weights before any step are the unregulated spill: another score than the PID init
    assert better["zero"]["initial_sdf"] != better["pid"]["initial_sdf"]


def test_a_structures_ceiling_does_not_depend_on_the_runs_start(pid_results):
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.experiment.ceilings import ceiling_config
    from mu2e_ablate.experiment.records import run_id

    pid_start = compose_run(["experiment=ars_resonator"])[1]
    from_zero = compose_run(["experiment=ars_resonator_zero"])[1]
    assert from_zero.policy.init == "zero"
    assert run_id(ceiling_config(pid_start)) == run_id(ceiling_config(from_zero))
    assert run_id(ceiling_config(pid_start)) == run_id(
        compose_run(["experiment=bptt_resonator"])[1]
    )
