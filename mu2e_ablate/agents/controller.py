"""A trained SB3 policy as a closed-loop controller of the batched simulator."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy

from mu2e_ablate.task import features as feat
from mu2e_ablate.task.spill_task import NonFiniteError


def deterministic_action(policy: BasePolicy, obs: torch.Tensor) -> torch.Tensor:
    """The policy's deterministic action on observations ``obs`` (B, n), shape (B, 1).

    For PPO's ``ActorCriticPolicy`` this is the mean action, computed the way
    ``get_distribution`` does but without building the Gaussian: its mode *is* that mean
    (with gSDE too), so the values are the same as ``_predict(obs, deterministic=True)``,
    and a learning curve or an evaluation no longer pays for a distribution (and its
    argument checks) at every step. Gradients flow (BPTT uses this). Other policies
    (SAC's squashed actor) go through ``_predict``; an SBX policy (``agents.flax_actors``)
    through its jitted mean action, on numpy (no gradient).
    """
    numpy_mean = getattr(policy, "numpy_mean_action", None)  # an SBX (JAX) policy's
    if callable(numpy_mean):
        mean = numpy_mean(obs.detach().cpu().numpy().astype(np.float32, copy=False))
        return torch.from_numpy(np.array(mean, dtype=np.float32)).reshape(-1, 1)
    if isinstance(policy, ActorCriticPolicy):
        features = BasePolicy.extract_features(policy, obs, policy.pi_features_extractor)
        return policy.action_net(policy.mlp_extractor.forward_actor(features))
    return policy._predict(obs, deterministic=True)


class PolicyController:
    """Deterministic action of ``policy`` on the scaled features ``feature_names`` (no gradients)."""

    def __init__(
        self,
        policy: BasePolicy,
        feature_names: Sequence[str],
        resonators: feat.ResonatorBank | None = None,
    ) -> None:
        self.policy = policy
        self.feature_names = list(feature_names)
        self.resonators = resonators
        """The resonators behind a ``Res`` feature (the closed loop builds the feature state with them)."""

    def observation(self, state: feat.FeatureState) -> torch.Tensor:
        """The policy's input: the scaled features as float32, shape (B, n)."""
        return feat.feature_vector(state, self.feature_names).to(torch.float32)

    @torch.no_grad()
    def __call__(self, state: feat.FeatureState) -> torch.Tensor:
        obs = self.observation(state)
        if not bool(torch.isfinite(obs).all()):
            raise NonFiniteError(
                f"non-finite observation at step {state.step}: {obs[~torch.isfinite(obs)][:3].tolist()}"
            )
        return deterministic_action(self.policy, obs).reshape(-1).to(state.error.dtype)
