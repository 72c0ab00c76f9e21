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

The model's constants and the feature layout are shared with the compiled linear loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mu2e_ablate.config.schema import EmaReward, RewardConfig, SumReward
from mu2e_ablate.sim import Disturbance, ReducedSpillModel
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.kernels import (
    CODES,
    MEMORY_COLUMNS,
    TAP_NOW,
    TAP_PREV,
    advance_spills,
    fill_observation,
)


@dataclass(frozen=True)
class FeatureColumns:
    """The kernels' description of ``feature_vector(state, feature_names)``, column by
    column, and the resonators behind its taps (float64 numpy arrays and floats)."""

    codes: np.ndarray
    """Column code (``kernels.CODES``, ``TAP_NOW``, ``TAP_PREV``), shape (n_columns,)."""
    index: np.ndarray
    """Resonator of a tap column (0 elsewhere), shape (n_columns,)."""
    divisor: np.ndarray
    """Scale each raw value is divided by, shape (n_columns,)."""
    feedback: np.ndarray
    """2 rho cos(2 pi f dt) per resonator, shape (K,) (K = 0 without resonators)."""
    pole_squared: float
    """rho^2 of the resonators (0 without them)."""

    @property
    def n_columns(self) -> int:
        return int(self.codes.shape[0])

    @classmethod
    def of(
        cls, feature_names: Sequence[str], resonators: feat.ResonatorBank | None
    ) -> FeatureColumns:
        codes: list[int] = []
        index: list[int] = []
        divisor: list[float] = []
        for name in feature_names:
            if name == feat.RESONATOR_TOKEN:
                if resonators is None:
                    raise ValueError("feature 'Res' needs a ResonatorBank")
                for k, div in enumerate(resonators.divisors()):
                    codes += [TAP_NOW, TAP_PREV]
                    index += [k, k]
                    divisor += [div, div]
            elif name in CODES:
                codes.append(CODES[name])
                index.append(0)
                divisor.append(feat.FEATURE_SCALES[name])
            else:
                # Also a feature the torch loop knows but the kernels do not: never skip a column.
                raise KeyError(
                    f"unknown state feature {name!r}: accepted {list(CODES) + [feat.RESONATOR_TOKEN]}"
                )
        return cls(
            np.array(codes, np.int64),
            np.array(index, np.int64),
            np.array(divisor, np.float64),
            np.array(resonators.feedback() if resonators else [], np.float64),
            resonators.pole * resonators.pole if resonators else 0.0,
        )


@dataclass(frozen=True)
class ModelConstants:
    """What the kernels need of a ``ReducedSpillModel``, as float64 numpy arrays and floats."""

    screen_decay: np.ndarray
    """exp(-t_j / tau) at the end of each sub-step j, shape (substeps,)."""
    transit: np.ndarray
    """Transit weights, shape (substeps, K lags)."""
    nominal_bin: float
    """Extracted fraction per bin of the nominal spill."""
    half_c2: float
    """c^2 / 2 of the triangle, E_in = exp(-c^2 delta^2 / 2)."""
    actuator_gain: float
    """Tune per unit screened command [unit tune]."""
    latency: int
    """Control steps between a command and its application."""
    fill_bins: int
    """Bins of transit fill-up (error 0, not scored)."""

    @classmethod
    def of(cls, model: ReducedSpillModel) -> ModelConstants:
        if type(model) is not ReducedSpillModel:
            # A subclass may change ``step``; the kernels know only this one model.
            raise TypeError(
                f"the compiled kernels run the reduced model only, not {type(model).__name__}"
            )
        cfg = model.cfg
        return cls(
            model.screen_decay.double().cpu().numpy(),
            model.transit_weights.double().cpu().numpy(),
            float(model.nominal_bin),
            float(model.half_c2),
            float(cfg.actuator_gain),
            int(cfg.latency_steps),
            int(cfg.fill_bins),
        )


@dataclass(frozen=True)
class SpillInputs:
    """One batch's disturbance as the kernels read it (float64, C-contiguous)."""

    uncontrolled: np.ndarray
    """Ramp plus ripple tune at every sub-step sample, shape (B, n_steps * substeps + 1)."""
    monitor_noise: np.ndarray
    """Monitor noise per step, shape (B, n_steps) [nominal rate]."""

    @classmethod
    def of(cls, model: ReducedSpillModel, disturbance: Disturbance) -> SpillInputs:
        cfg = model.cfg
        # The torch model's own sum, in its dtype, so both start from the same numbers.
        uncontrolled = model.initial_state(disturbance).uncontrolled_tune.double().cpu().numpy()
        noise = disturbance.monitor_noise.to(model.dtype).double().cpu().numpy()
        # The kernels do not check bounds: a batch drawn for another spill length must not reach them.
        expected = (cfg.n_steps, cfg.n_steps * cfg.substeps + 1)
        if (noise.shape[1], uncontrolled.shape[1]) != expected:
            raise ValueError(
                f"disturbance of {noise.shape[1]} steps and {uncontrolled.shape[1]} tune samples: "
                f"the model expects {expected[0]} and {expected[1]}"
            )
        return cls(np.ascontiguousarray(uncontrolled), np.ascontiguousarray(noise))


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
    reward ``reward``, stepped in compiled float64 code (see module docstring)."""

    def __init__(
        self,
        model: ReducedSpillModel,
        feature_names: Sequence[str],
        resonators: feat.ResonatorBank | None,
        reward: RewardConfig,
    ) -> None:
        self.model = model
        self.constants = ModelConstants.of(model)
        self.columns = FeatureColumns.of(feature_names, resonators)
        if isinstance(reward, EmaReward):
            self.ema_alpha = float(reward.alpha)
        elif isinstance(reward, SumReward):
            self.ema_alpha = -1.0
        else:
            raise TypeError(
                f"unknown reward schema {type(reward).__name__}: accepted EmaReward, SumReward"
            )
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
            self.ema_alpha,
            delivered,
            observed,
            reward,
        )
        self.step_index += 1
        return CompiledStep(self._observation(), reward, delivered, observed)
