"""B spills of the reduced model stepped by compiled code: the env's fast path.

Each RL run steps the VecEnv thousands of times, and through the torch model each step is
dozens of small tensor ops whose interpreter overhead dominates (docs/performance.md has the
figures and the command). ``CompiledSpills`` does the same
step for all B spills in one numba call, in float64: the physics of ``ReducedSpillModel.step``, the timing of ``closed_loop.advance``,
the features of ``features.observe``/``feature_vector`` and the rewards of
``rewards.reward_step``, line by line (the kernel: ``task.kernels.advance_spills``). The
test suite checks observations, rewards and rates against the torch task in float64 (to
1e-10, the resonators' gain of ~200 on rounding); with ``sim.dtype=float32`` the two
differ in the 6th-7th digit, the torch side's rounding (as for ``task.linear_loop``).

The kernel's inputs (the model's constants, the feature layout, the disturbance, the reward)
are built by ``task.kernel_inputs``, as for the compiled linear loop. The actor loop
(``task.actor_loop``) steps its spills through this class too, reading the state between
steps for its adjoint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mu2e_ablate.config.schema import RewardConfig, SumReward
from mu2e_ablate.sim import Disturbance, ReducedSpillModel
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.kernel_inputs import FeatureColumns, ModelConstants, SpillInputs, StepReward
from mu2e_ablate.task.kernels import MEMORY_COLUMNS, advance_spills, fill_observation


@dataclass
class CompiledStep:
    """Outcome of one compiled step of B spills (float64 arrays, fresh each step)."""

    observation: np.ndarray
    """Scaled state features, shape (B, n_columns)."""
    reward: np.ndarray
    delivered: np.ndarray
    observed: np.ndarray


class CompiledSpills:
    """B synchronised spills of ``model`` with the features ``feature_names`` and the
    reward ``reward``, stepped in compiled float64 code (see module docstring).

    Between steps, ``extracted`` (B,), ``screened`` (B,) and ``pending`` (B, latency) are the
    spills' extracted fraction, screened command and queue of commands not yet applied
    (oldest first); a driver may read them, never write them."""

    def __init__(
        self,
        model: ReducedSpillModel,
        feature_names: Sequence[str],
        resonators: feat.ResonatorBank | None,
        reward: RewardConfig | None,
    ) -> None:
        """``reward=None``: the driver reads no reward (the kernel computes the sum's, cheap)."""
        self.model = model
        self.constants = ModelConstants.of(model)
        self.columns = FeatureColumns.of(feature_names, resonators)
        self.step_reward = StepReward.of(reward if reward is not None else SumReward())
        self.step_index = 0
        self._inputs: SpillInputs | None = None

    def reset(self, disturbance: Disturbance) -> np.ndarray:
        """Start the batch's spills; returns the first observation (B, n_columns)."""
        self._inputs = inputs = SpillInputs.of(self.model, disturbance)
        batch = inputs.uncontrolled.shape[0]
        c = self.constants
        u0 = inputs.uncontrolled[:, 0]
        # The triangle at its size for the tune at t = 0, nothing in transit.
        self.extracted = np.exp(-c.half_c2 * u0 * u0)
        self.screened = np.zeros(batch)
        self.pending = np.zeros((batch, c.latency))
        self.arrivals = np.zeros((batch, c.transit.shape[1]))
        self.memory = np.zeros((batch, MEMORY_COLUMNS))
        self.res = np.zeros((batch, self.columns.feedback.shape[0]))
        self.prev_res = np.zeros_like(self.res)
        self.accumulator = np.zeros(batch)
        self.step_index = 0
        return self._observation()

    @property
    def inputs(self) -> SpillInputs:
        """The batch's disturbance as the kernels read it (since the last ``reset``)."""
        if self._inputs is None:
            raise RuntimeError("call reset() before reading the inputs")
        return self._inputs

    def _observation(self) -> np.ndarray:
        batch = self.memory.shape[0]
        observation = np.empty((batch, self.columns.n_columns))
        counted = max(self.step_index - self.constants.fill_bins, 0)
        fill_observation(
            self.memory,
            self.res,
            self.prev_res,
            counted,
            self.columns.codes,
            self.columns.index,
            self.columns.divisor,
            observation,
        )
        return observation

    def step(self, command: np.ndarray) -> CompiledStep:
        """Apply the commands a_t (B,), already clipped to [-1, 1], for one control step."""
        if self._inputs is None:
            raise RuntimeError("call reset() before step()")
        n_steps = self._inputs.monitor_noise.shape[1]
        if self.step_index >= n_steps:
            raise IndexError(
                f"spill is over: step {self.step_index} of {n_steps}; reset() starts the next spills"
            )
        batch = self.memory.shape[0]
        command = np.ascontiguousarray(command, dtype=np.float64)
        if command.shape != (batch,):
            raise ValueError(f"command of shape {command.shape}: expected ({batch},)")
        c = self.constants
        delivered, observed, reward = np.empty(batch), np.empty(batch), np.empty(batch)
        advance_spills(
            self.step_index,
            command,
            self._inputs.uncontrolled,
            self._inputs.monitor_noise,
            c.screen_decay,
            c.transit,
            c.nominal_bin,
            c.half_c2,
            c.actuator_gain,
            c.fill_bins,
            self.extracted,
            self.screened,
            self.pending,
            self.arrivals,
            self.memory,
            self.res,
            self.prev_res,
            self.columns.feedback,
            self.columns.pole_squared,
            self.accumulator,
            self.step_reward.kind,
            self.step_reward.ema_alpha,
            delivered,
            observed,
            reward,
        )
        self.step_index += 1
        return CompiledStep(self._observation(), reward, delivered, observed)
