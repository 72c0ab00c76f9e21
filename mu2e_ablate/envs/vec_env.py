"""Batched stable-baselines3 ``VecEnv`` over the spill simulator (``sim.backend``).

All B spills advance in one call per step (on the reduced model one compiled kernel,
``task.compiled_spills``; on the tracking backend one batch of tensor ops): training never
loops over environments in Python. The spills are synchronised (they start and end together), so
on the last step every env reports ``done`` with ``TimeLimit.truncated`` and its
``terminal_observation``, and the batch restarts on fresh episodes.

Episodes: the k-th spill drawn is episode ``base + k // episode_reuse`` of the setting's
training stream, so ``episode_reuse = K`` replays each disturbance for K spills (the
paper changed its disturbance seed only every so many spills). ``seed(s)`` sets the
base to ``s * 2**20`` for the next reset.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from mu2e_ablate.config.schema import RewardConfig, SimConfig, StateConfig
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.spill_task import SpillTask


class Mu2eSpillVecEnv(VecEnv):
    """B synchronised Mu2e spills as one SB3 VecEnv."""

    render_mode = None

    def __init__(
        self,
        sim: SimConfig,
        state: StateConfig,
        reward: RewardConfig,
        setting_seed: int,
        num_envs: int,
        purpose: Purpose = Purpose.TRAIN,
        episode_reuse: int = 1,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs} is invalid: accepted an integer >= 1")
        if episode_reuse < 1:
            raise ValueError(f"episode_reuse={episode_reuse} is invalid: accepted an integer >= 1")
        self.task = SpillTask(sim, state, reward)
        self.setting_seed = int(setting_seed)
        self.purpose = purpose
        self.episode_reuse = int(episode_reuse)
        self._episode_base = 0
        self._spills_drawn = 0
        self.episodes: list[Episode] = []
        """The spills of the current batch, one per env."""
        self._actions: np.ndarray | None = None
        self._episode_returns = np.zeros(num_envs)
        self._env_attrs: list[dict[str, Any]] = [{} for _ in range(num_envs)]
        obs_space = spaces.Box(-np.inf, np.inf, (self.task.n_features,), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        super().__init__(num_envs, obs_space, act_space)

    def _next_episodes(self) -> list[Episode]:
        first = self._spills_drawn
        self._spills_drawn += self.num_envs
        self.episodes = [
            Episode(self.setting_seed, self.purpose, self._episode_base + k // self.episode_reuse)
            for k in range(first, first + self.num_envs)
        ]
        return self.episodes

    def reset(self) -> np.ndarray:
        if self._seeds[0] is not None:
            self._episode_base = int(self._seeds[0]) * 2**20
            self._spills_drawn = 0
        self._reset_seeds()
        self._reset_options()
        self._episode_returns[:] = 0.0
        return self.task.reset(self._next_episodes()).numpy().astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async must come first"
        result = self.task.step(torch.from_numpy(self._actions))
        obs = result.observation.numpy().astype(np.float32)
        rewards = result.reward.numpy().astype(np.float32)
        self._episode_returns += rewards
        spill_rate = result.spill_rate.numpy()
        infos: list[dict[str, Any]] = [{"spill_rate": float(r)} for r in spill_rate]
        dones = np.full(self.num_envs, result.truncated)
        if result.truncated:
            for i, info in enumerate(infos):
                info["terminal_observation"] = obs[i]
                info["TimeLimit.truncated"] = True
                info["episode"] = {"r": float(self._episode_returns[i]), "l": self.task.n_steps}
            self._episode_returns[:] = 0.0
            obs = self.task.reset(self._next_episodes()).numpy().astype(np.float32)
        return obs, rewards, dones, infos

    def step_spills(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """One step of every spill without SB3's per-env bookkeeping (no infos, no
        restart): (observations, rewards in float64, whether the spills ended), for a caller
        that scores whole spills and calls ``reset`` itself (ARS's candidates)."""
        commands = np.asarray(actions, dtype=np.float64).reshape(self.num_envs)
        obs, rewards, ended = self.task.step_arrays(commands)
        return obs.astype(np.float32), rewards, ended

    def close(self) -> None:
        pass

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        chosen = [indices] if isinstance(indices, int) else [int(i) for i in indices]
        bad = [i for i in chosen if not 0 <= i < self.num_envs]
        if bad:
            raise IndexError(f"env indices {bad} are out of range: accepted 0..{self.num_envs - 1}")
        return chosen

    # The B spills share one Python object, so per-env attributes live in ``_env_attrs``
    # (SB3's contract: set_attr/get_attr act on the envs ``indices`` name, and only on them).

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None for _ in self._indices(indices)]
        return [
            self._env_attrs[i][attr_name]
            if attr_name in self._env_attrs[i]
            else getattr(self, attr_name)
            for i in self._indices(indices)
        ]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        chosen = self._indices(indices)
        if len(chosen) == self.num_envs:  # every env: the shared attribute itself
            setattr(self, attr_name, value)
            for attrs in self._env_attrs:
                attrs.pop(attr_name, None)
            return
        for i in chosen:
            self._env_attrs[i][attr_name] = value

    def env_method(
        self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
    ) -> list[Any]:
        """Call the method once (all envs are this one object) and give each env of
        ``indices`` its result."""
        chosen = self._indices(indices)
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in chosen]

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None
    ) -> list[bool]:
        return [False for _ in self._indices(indices)]
