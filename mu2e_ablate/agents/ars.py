"""Augmented random search (sb3-contrib's ``ARS``) with every candidate of an iteration
scored at once on the project's batched VecEnv.

sb3-contrib scores its ``2 n_delta`` candidates one after the other through
``evaluate_policy`` on one env. Here the VecEnv holds ``2 n_delta n_eval_episodes`` spills
and each candidate drives its own: one step of the VecEnv advances every candidate by
one control step, with the actions of all candidates from one batched forward pass
(``torch.func.vmap`` over the stacked candidate weights). The update itself is
sb3-contrib's (``ARS._do_one_update``): the same directions, top-k selection and step.

Common random numbers (``common_spills``): the two members of an antithetic pair,
``w + delta`` and ``w - delta``, regulate the same spills, so the difference of their
returns, which makes the step, holds the actor's effect and not the spills' luck. The
env's episodes are laid out for it: slot ``k`` runs candidate ``i + s n_delta`` on pair
spill ``e`` with ``k = 2 (e n_delta + i) + s``, and with ``episode_reuse = 2`` the two
signs of a pair draw one episode.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from sb3_contrib import ARS
from sb3_contrib.common.vec_env.async_eval import AsyncEval
from stable_baselines3.common.callbacks import BaseCallback
from torch.func import functional_call, vmap

from mu2e_ablate.agents.policies import linear_actor
from mu2e_ablate.envs import Mu2eSpillVecEnv


def slot_layout(n_delta: int, n_eval_episodes: int) -> np.ndarray:
    """Candidate index of each env slot (see the module docstring), shape (2 n_delta E,)."""
    slots = np.empty(2 * n_delta * n_eval_episodes, dtype=np.int64)
    for e in range(n_eval_episodes):
        for i in range(n_delta):
            for s in range(2):
                slots[2 * (e * n_delta + i) + s] = i + s * n_delta
    return slots


class BatchedArs(ARS):
    """sb3-contrib's ARS whose candidates are scored in one pass of a ``Mu2eSpillVecEnv``
    of ``2 n_delta n_eval_episodes`` spills (``env_layout``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        expected = self.pop_size * self.n_eval_episodes
        if self.env is not None and self.env.num_envs != expected:
            raise ValueError(
                f"the VecEnv has {self.env.num_envs} spills: accepted 2 n_delta n_eval_episodes = {expected}"
            )

    def _linear_actions(
        self, candidate_weights: torch.Tensor, layout: np.ndarray
    ) -> Callable[[np.ndarray], np.ndarray] | None:
        """For a linear policy (``w . f + b``, the env clips), each slot's action as one
        product with its candidate's row: no module call per step. None for the MLP."""
        layer = linear_actor(self.policy)
        if layer is None:
            return None
        n = layer.in_features  # the flat vector is [weight (1, n), bias (1)]: parameters()' order
        rows = candidate_weights.detach().double().cpu().numpy()[layout]
        weights, bias = rows[:, :n], rows[:, n]
        return lambda obs: np.einsum("bn,bn->b", obs, weights) + bias

    def _batched_actions(
        self, candidate_weights: torch.Tensor, layout: np.ndarray
    ) -> Callable[[np.ndarray], np.ndarray]:
        """Any policy: one ``vmap`` over the candidates' stacked parameters per step."""
        stacked, offset = {}, 0
        for name, param in self.policy.named_parameters():  # ``load_from_vector``'s order
            size = param.numel()
            block = candidate_weights[:, offset : offset + size].to(torch.float32)
            stacked[name] = block.reshape(self.pop_size, *param.shape)
            offset += size
        order = np.argsort(layout, kind="stable")  # slots grouped by candidate

        def forward(params: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
            return functional_call(self.policy, params, (x,))

        batched = vmap(forward)

        def act(obs: np.ndarray) -> np.ndarray:
            grouped = torch.from_numpy(obs[order]).reshape(self.pop_size, self.n_eval_episodes, -1)
            with torch.no_grad():
                actions = batched(stacked, grouped).reshape(-1).double().numpy()
            out = np.empty_like(actions)
            out[order] = actions
            return out

        return act

    def evaluate_candidates(
        self, candidate_weights: torch.Tensor, callback: BaseCallback, async_eval: AsyncEval | None
    ) -> torch.Tensor:
        """The return of each candidate: the sum of its rewards over its spills."""
        assert async_eval is None, "BatchedArs scores its candidates on one batched VecEnv"
        env = self.env
        assert isinstance(env, Mu2eSpillVecEnv)
        layout = slot_layout(self.n_delta, self.n_eval_episodes)
        act = self._linear_actions(candidate_weights, layout)
        if act is None:
            act = self._batched_actions(candidate_weights, layout)
        self.ep_info_buffer = deque()  # the logs show this iteration's candidates only
        callback.on_rollout_start()
        obs = env.reset()
        returns = np.zeros(env.num_envs)
        done = False
        while not done:
            obs, rewards, done = env.step_spills(act(obs))
            returns += rewards
            self.num_timesteps += env.num_envs
            callback.on_step()
        per_candidate = np.zeros(self.pop_size)
        np.add.at(per_candidate, layout, returns)
        self._mimic_monitor_wrapper(returns, np.full(env.num_envs, env.task.n_steps))
        callback.on_rollout_end()
        return torch.as_tensor(per_candidate, dtype=torch.float32, device=self.device)
