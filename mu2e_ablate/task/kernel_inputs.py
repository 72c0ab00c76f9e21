"""What the numba kernels (``task.kernels``) read, made from the torch-side objects: the
feature layout (``FeatureColumns``), the reduced model's constants (``ModelConstants``), one
batch's disturbance (``SpillInputs``) and the per-step reward (``StepReward``), as float64
numpy arrays, floats and the kernels' integer codes.

Every compiled driver builds its kernel arguments here, the env's step
(``task.compiled_spills``), the linear loop (``task.linear_loop``) and the actor loop
(``task.actor_loop``), so all read one model, one feature layout and one disturbance the
same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np

from mu2e_ablate.config.schema import EmaReward, RewardConfig, SumReward
from mu2e_ablate.sim import Disturbance, ReducedSpillModel
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.kernels import REWARD_EMA, REWARD_SUM, Column


@dataclass(frozen=True)
class FeatureColumns:
    """The kernels' description of ``feature_vector(state, feature_names)``, column by
    column, and the resonators behind its taps (float64 numpy arrays and floats)."""

    codes: np.ndarray
    """Column code (``kernels.Column``), shape (n_columns,)."""
    index: np.ndarray
    """Resonator of a tap column (0 elsewhere), shape (n_columns,)."""
    divisor: np.ndarray
    """Scale each raw value is divided by, shape (n_columns,)."""
    feedback: np.ndarray
    """2 rho cos(2 pi f dt) per resonator, shape (K,) (K = 0 without resonators)."""
    pole_squared: float
    """rho^2 of the resonators (0 without them)."""

    def __post_init__(self) -> None:
        # The kernels' last guard is a compiled raise without the column: refuse here first.
        known = {int(c) for c in Column}
        for i, code in enumerate(self.codes.tolist()):
            if code not in known:
                raise ValueError(
                    f"unknown feature column code {code!r} (column {i}): accepted "
                    + ", ".join(f"{int(c)} ({c.name})" for c in Column)
                )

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
            if name not in feat.FEATURE_CODES:  # never a skipped column, nor one of zeros
                raise feat.unknown_feature(name)
            if name == feat.RESONATOR_TOKEN:
                if resonators is None:
                    raise ValueError("feature 'Res' needs a ResonatorBank")
                taps = [int(c) for c in feat.FEATURE_CODES[name]]
                for k, div in enumerate(resonators.divisors()):
                    codes += taps
                    index += [k] * len(taps)
                    divisor += [div] * len(taps)
            else:
                codes.append(int(feat.feature_code(name)))
                index.append(0)
                divisor.append(feat.FEATURE_SCALES[name])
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


LoopArguments: TypeAlias = tuple[
    np.ndarray, np.ndarray, float, float, float, int, int,
    np.ndarray, np.ndarray, np.ndarray, np.ndarray, float,
]  # fmt: skip


def loop_arguments(constants: ModelConstants, columns: FeatureColumns) -> LoopArguments:
    """The model's and the feature layout's arguments of the whole-loop kernels
    (``linear_closed_loop``, ``closed_loop_adjoint``), in their order: numba takes flat
    arguments, and this is the one place that lists them."""
    c = constants
    return (
        c.screen_decay,
        c.transit,
        c.nominal_bin,
        c.half_c2,
        c.actuator_gain,
        c.latency,
        c.fill_bins,
        columns.codes,
        columns.index,
        columns.divisor,
        columns.feedback,
        columns.pole_squared,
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


@dataclass(frozen=True)
class StepReward:
    """A per-step reward of ``task.rewards.reward_step`` as the env's kernel reads it."""

    kind: int
    """``kernels.REWARD_EMA`` or ``kernels.REWARD_SUM``."""
    ema_alpha: float
    """EMA weight of the newest |e| (0 for the sum, which has no parameter)."""

    @classmethod
    def of(cls, reward: RewardConfig) -> StepReward:
        # The whole-spill SDF reward is not a per-step one: ``SpillTask`` sums it from the
        # delivered rates for either stepping path.
        if isinstance(reward, EmaReward):
            return cls(REWARD_EMA, float(reward.alpha))
        if isinstance(reward, SumReward):
            return cls(REWARD_SUM, 0.0)
        raise TypeError(
            f"unknown reward schema {type(reward).__name__}: accepted EmaReward, SumReward"
        )
