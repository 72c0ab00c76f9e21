"""The batched spill-regulation task shared by the gymnasium env and the SB3 VecEnv.

One object steps B spills of the simulator (``sim.backend``) together: it turns commands into
observations (the chosen state features), rewards and spill rates, using the one
definition of features (``mu2e_ablate.task.features``) and rewards (``mu2e_ablate.task.rewards``).

On the reduced model it steps them in compiled float64 code (``task.compiled_spills``, the
same physics, features and rewards, faster: ``make bench``, docs/performance.md); any other
backend (tracking) goes through the torch model. The results are
then float64 tensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mu2e_ablate.config.schema import EmaReward, RewardConfig, SdfReward, SimConfig, StateConfig
from mu2e_ablate.sim import Disturbance, Episode, ReducedSpillModel, draw_disturbance, make_model
from mu2e_ablate.task import features as feat
from mu2e_ablate.task import rewards
from mu2e_ablate.task.closed_loop import advance
from mu2e_ablate.task.compiled_spills import CompiledSpills, CompiledStep


class NonFiniteError(FloatingPointError):
    """A NaN or infinity appeared in a command or an observation."""


@dataclass
class StepResult:
    """Outcome of one step of B spills (tensors of shape (B,) unless noted)."""

    observation: torch.Tensor
    """Scaled state features, shape (B, n_features)."""
    reward: torch.Tensor
    spill_rate: torch.Tensor
    """x_t, the observed normalised spill rate of the step just taken."""
    delivered_rate: torch.Tensor
    """The delivered rate of that step (no monitor noise)."""
    truncated: bool
    """True on the last step of the spill (all B spills end together)."""


class SpillTask:
    """B synchronised spills under regulation.

    ``compiled``: step with ``CompiledSpills`` (None: whenever the model is the reduced one;
    False forces the torch model, the reference the tests compare with).
    """

    def __init__(
        self,
        sim: SimConfig,
        state: StateConfig,
        reward: RewardConfig,
        *,
        compiled: bool | None = None,
    ) -> None:
        self.sim_cfg, self.state_cfg, self.reward_cfg = sim, state, reward
        # The whole-spill SDF reward is summed here from the delivered rates, for either
        # stepping path; the per-step reward both paths compute is then not used.
        self.spill_sdf: rewards.SpillSdf | None = None
        step_reward = EmaReward() if isinstance(reward, SdfReward) else reward
        self._step_reward = step_reward
        self.model = make_model(sim)
        self.feature_names: list[str] = list(state.features)
        self.resonators = feat.resonator_bank(state, sim)
        if compiled is None:
            compiled = type(self.model) is ReducedSpillModel
        self._compiled: CompiledSpills | None = None
        if compiled:
            if not isinstance(self.model, ReducedSpillModel):
                raise TypeError(
                    f"compiled=True needs sim.backend=reduced, not {sim.backend!r} "
                    "(compiled=None picks the torch path for it)"
                )
            self._compiled = CompiledSpills(
                self.model, self.feature_names, self.resonators, step_reward
            )
        self._disturbance: Disturbance | None = None
        self._state: Any = None
        self._features: feat.FeatureState | None = None
        self._reward: rewards.RewardState | None = None

    @property
    def n_features(self) -> int:
        return len(feat.feature_columns(self.feature_names, self.resonators))

    @property
    def n_steps(self) -> int:
        return self.sim_cfg.n_steps

    def reset(self, episodes: Sequence[Episode]) -> torch.Tensor:
        """Start the spills ``episodes``; returns the first observation, shape (B, n_features)."""
        self._disturbance = draw_disturbance(self.sim_cfg, episodes)
        if isinstance(self.reward_cfg, SdfReward):
            self.spill_sdf = rewards.SpillSdf.start(len(episodes))
        if self._compiled is not None:
            return torch.from_numpy(self._compiled.reset(self._disturbance))
        self._state = self.model.initial_state(self._disturbance)
        batch = len(episodes)
        self._features = feat.initial_features(
            batch, self.model.dtype, self.model.device, self.resonators
        )
        self._reward = rewards.initial_reward(batch, self.model.dtype, self.model.device)
        return feat.feature_vector(self._features, self.feature_names)

    @property
    def step_index(self) -> int:
        if self._compiled is not None:
            return self._compiled.step_index
        return 0 if self._state is None else self._state.step

    def step(self, command: torch.Tensor) -> StepResult:
        """Apply commands a_t (shape (B,), clipped to [-1, 1]) and advance one step."""
        if self._compiled is not None:
            out = self._compiled_arrays(command.detach().double().cpu().numpy().reshape(-1))
            return StepResult(
                observation=torch.from_numpy(out.observation),
                reward=torch.from_numpy(out.reward),
                spill_rate=torch.from_numpy(out.observed),
                delivered_rate=torch.from_numpy(out.delivered),
                truncated=self.step_index >= self.sim_cfg.n_steps,
            )
        result = self._torch_step(command)
        if self.spill_sdf is not None:  # only then is there anything to convert
            result.reward = torch.from_numpy(
                self._spill_reward(
                    result.reward.double().numpy(), result.delivered_rate.double().numpy()
                )
            ).to(result.reward.dtype)
        return result

    def step_arrays(self, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """``step`` for numpy callers that need only (observations (B, n), rewards (B,),
        whether the spills ended), in float64; the compiled path then makes no tensors."""
        if self._compiled is not None:
            out = self._compiled_arrays(np.asarray(commands, dtype=np.float64).reshape(-1))
            return out.observation, out.reward, self.step_index >= self.sim_cfg.n_steps
        result = self.step(torch.from_numpy(np.asarray(commands, dtype=np.float64)))
        return result.observation.double().numpy(), result.reward.double().numpy(), result.truncated

    def _spill_reward(self, reward: np.ndarray, delivered: np.ndarray) -> np.ndarray:
        """``reward=sdf``: the spill's SDF at its last step and 0 before (the per-step
        reward of the stepping path is not used); any other reward as it is."""
        if self.spill_sdf is None:
            return reward
        self.spill_sdf.add(delivered, self.step_index - 1, self.sim_cfg.fill_bins)
        if self.step_index >= self.sim_cfg.n_steps:
            return self.spill_sdf.value()
        return np.zeros_like(reward)

    def _torch_step(self, command: torch.Tensor) -> StepResult:
        if (
            self._state is None
            or self._features is None
            or self._reward is None
            or self._disturbance is None
        ):
            raise RuntimeError("call reset() before step()")
        if not bool(torch.isfinite(command).all()):
            raise NonFiniteError(
                f"non-finite command at step {self._state.step}: {command[~torch.isfinite(command)][:3].tolist()}"
            )
        command = torch.clamp(command.to(self.model.dtype), -1.0, 1.0)
        self._state, self._features, delivered, observed = advance(
            self.model, self._state, self._features, command, self._disturbance
        )
        self._reward, reward = rewards.reward_step(
            self._step_reward, self._reward, self._features.error
        )
        observation = feat.feature_vector(self._features, self.feature_names)
        if not bool(torch.isfinite(observation).all()):
            raise NonFiniteError(f"non-finite observation at step {self._state.step - 1}")
        return StepResult(
            observation=observation,
            reward=reward,
            spill_rate=observed,
            delivered_rate=delivered,
            truncated=self._state.step >= self.sim_cfg.n_steps,
        )

    def _compiled_arrays(self, values: np.ndarray) -> CompiledStep:
        """One compiled step of the commands ``values`` (B,), checked and clipped; the
        reward is the run's (``_spill_reward``)."""
        compiled = self._compiled
        if compiled is None or self._disturbance is None:
            raise RuntimeError("call reset() before step()")
        if not np.isfinite(values).all():
            raise NonFiniteError(
                f"non-finite command at step {self.step_index}: {values[~np.isfinite(values)][:3].tolist()}"
            )
        out = compiled.step(np.clip(values, -1.0, 1.0))
        if not np.isfinite(out.observation).all():
            raise NonFiniteError(f"non-finite observation at step {self.step_index - 1}")
        out.reward = self._spill_reward(out.reward, out.delivered)
        return out
