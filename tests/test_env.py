"""Mu2eSpill-v0 and the batched VecEnv: API checkers, determinism, agreement."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import mu2e_ablate  # noqa: F401  (registers the env)
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.config.schema import EmaReward, StateConfig
from mu2e_ablate.envs import Mu2eSpillEnv, Mu2eSpillVecEnv
from mu2e_ablate.sim.seeding import Purpose


@pytest.mark.filterwarnings("ignore:.*Box observation space.*")
def test_env_passes_gymnasium_and_sb3_checkers():
    env = gym.make("Mu2eSpill-v0", setting_seed=3, preset="mu2e", state="pid_act", reward="ema")
    gym_check_env(env.unwrapped)
    sb3_check_env(env.unwrapped)


@pytest.mark.parametrize("state, n", [("pid_act", 4), ("pid", 3), ("cd_over1", 4)])
def test_observation_is_float32_box_of_the_chosen_features(state, n):
    env = gym.make("Mu2eSpill-v0", setting_seed=0, state=state)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (n,) and obs.dtype == np.float32
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rates, rewards = [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(np.array([a], dtype=np.float32))
        out.append(obs)
        rates.append(info["spill_rate"])
        rewards.append(r)
    return np.array(out), np.array(rates), np.array(rewards), term, trunc


def test_truncated_after_430_steps_with_spill_rate_info():
    env = gym.make("Mu2eSpill-v0", setting_seed=1, preset="pathological", reward="sum")
    actions = np.zeros(430)
    _, rates, rewards, term, trunc = rollout(env, 0, actions)
    assert trunc and not term
    assert rates.shape == (430,) and 0.5 < rates[10:].mean() < 1.5
    assert np.all(np.diff(rewards[6:]) <= 0)  # -SUM can only fall


def test_same_seed_same_trajectory_other_seed_differs():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, 430)
    env = gym.make("Mu2eSpill-v0", setting_seed=2)
    a = rollout(env, 11, actions)
    b = rollout(gym.make("Mu2eSpill-v0", setting_seed=2), 11, actions)
    c = rollout(env, 12, actions)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert not np.array_equal(a[1], c[1])


def test_vec_env_steps_all_spills_and_matches_single_env():
    sim = load_sim_config("mu2e")
    vec = Mu2eSpillVecEnv(sim, StateConfig(), EmaReward(), setting_seed=4, num_envs=8)
    obs = vec.reset()
    assert obs.shape == (8, 4) and obs.dtype == np.float32
    actions = np.random.default_rng(1).uniform(-0.2, 0.2, (430, 8, 1)).astype(np.float32)
    rates = []
    for t in range(430):
        obs, rew, done, infos = vec.step(actions[t])
        rates.append([i["spill_rate"] for i in infos])
    assert done.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert infos[0]["terminal_observation"].shape == (4,)
    # spill 3 of the batch is training episode 3 of setting 4
    single = Mu2eSpillEnv(setting_seed=4, purpose=Purpose.TRAIN)
    single.reset(options={"episode": 3})
    single_rates = [single.step(actions[t, 3])[4]["spill_rate"] for t in range(430)]
    assert np.allclose(np.array(rates)[:, 3], single_rates, atol=1e-6)
    # the next batch is on fresh spills
    assert vec.task.step_index == 0


def _vec_spills(vec, batches: int) -> list[np.ndarray]:
    """The spill rates of ``batches`` whole batches of ``vec``, every env given the same
    commands: (430, num_envs) each."""
    commands = np.random.default_rng(2).uniform(-0.2, 0.2, 430).astype(np.float32)
    out = []
    for _ in range(batches):
        rates = []
        for t in range(430):
            _, _, done, infos = vec.step(np.full((vec.num_envs, 1), commands[t]))
            rates.append([i["spill_rate"] for i in infos])
        assert done.all()
        out.append(np.array(rates))
    return out


def _single_spill(episode: int) -> np.ndarray:
    """The spill rate of training episode ``episode`` of setting 0 in the single env, under
    ``_vec_spills``'s commands."""
    commands = np.random.default_rng(2).uniform(-0.2, 0.2, 430).astype(np.float32)
    env = Mu2eSpillEnv(setting_seed=0, purpose=Purpose.TRAIN)
    env.reset(options={"episode": episode})
    return np.array([env.step(commands[t : t + 1])[4]["spill_rate"] for t in range(430)])


def test_vec_env_episode_reuse_replays_disturbances():
    """``episode_reuse=2``: envs 0 and 1 run one spill (the same disturbance, monitor noise
    included), envs 2 and 3 the next; the next batch goes on with the episodes after them."""
    sim = load_sim_config("mu2e")
    vec = Mu2eSpillVecEnv(
        sim, StateConfig(), EmaReward(), setting_seed=0, num_envs=4, episode_reuse=2
    )
    vec.reset()
    first, second = _vec_spills(vec, 2)
    for batch in (first, second):
        assert np.array_equal(batch[:, 0], batch[:, 1]) and np.array_equal(batch[:, 2], batch[:, 3])
        assert np.abs(batch[:, 0] - batch[:, 2]).max() > 0.05  # two spills, not one
    # ... which are training episodes 0, 1, then 2, 3 of the setting
    for batch, episodes in ((first, (0, 1)), (second, (2, 3))):
        for env, episode in zip((0, 2), episodes):
            assert np.allclose(batch[:, env], _single_spill(episode), atol=1e-6)
    # seed(s): the next reset starts at episode s * 2**20
    vec.seed(1)
    vec.reset()
    (seeded,) = _vec_spills(vec, 1)
    assert np.allclose(seeded[:, 0], _single_spill(2**20), atol=1e-6)
