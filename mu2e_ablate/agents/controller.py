"""A trained SB3 policy as a closed-loop controller of the batched simulator."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from stable_baselines3.common.policies import BasePolicy

from mu2e_ablate.task import features as feat
from mu2e_ablate.task.spill_task import NonFiniteError


class PolicyController:
    """Deterministic action of ``policy`` on the scaled features ``feature_names``."""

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

    @torch.no_grad()
    def __call__(self, state: feat.FeatureState) -> torch.Tensor:
        obs = feat.feature_vector(state, self.feature_names).to(torch.float32)
        if not bool(torch.isfinite(obs).all()):
            raise NonFiniteError(
                f"non-finite observation at step {state.step}: {obs[~torch.isfinite(obs)][:3].tolist()}"
            )
        action = self.policy._predict(obs, deterministic=True)
        return action.reshape(-1).to(state.error.dtype)
