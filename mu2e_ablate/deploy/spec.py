"""What an exported controller computes, in floating point: a = clip(w . f + b, -1, 1) on
the scaled state features f of ``task.features`` (the PID is such a controller on P, I, D).

``ControllerSpec`` holds every number of that step with its unit: the feature columns,
each column's divisor (its scale), the weights and bias, the resonators' frequencies,
pole radius and step, the fill-up bins during which the error is held at 0, the clip, and
the loop latency the controller was trained with (the plant's, not the controller's: it
is recorded so the firmware is run in the loop it was tuned for).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.controllers.pid_weights import pid_feature_weights
from mu2e_ablate.task import features as feat

PID_FEATURES = ("P", "I", "D")
"""The columns of the PID as a linear controller."""


@dataclass(frozen=True)
class ControllerSpec:
    """A linear spill regulator over scaled state features (float, every unit named)."""

    columns: tuple[str, ...]
    """Feature columns (``features.feature_columns``): P, I, D, Act, CD, Over1, R<f>a, R<f>b."""
    divisors: tuple[float, ...]
    """Scale of each column: the feature is its raw value divided by this [1]."""
    weights: tuple[float, ...]
    """Weight of each scaled column [command per unit feature]."""
    bias: float
    """Constant term [command]."""
    resonator_hz: tuple[float, ...]
    """Resonator frequencies [Hz] (empty: no resonator)."""
    resonator_pole: float
    """Pole radius rho of every resonator [1]."""
    step_ms: float
    """Control step [ms]: the resonators' dt, and the loop period."""
    fill_bins: int
    """Samples after the spill's start during which the error is 0 (the monitor fills)."""
    latency_steps: int
    """Loop latency the controller was trained with [steps] (the actuator's, recorded)."""
    setpoint: float = 1.0
    """The error is e = x - setpoint, x the monitor's rate [nominal rate]."""
    clip: float = 1.0
    """The command is clipped to [-clip, clip] [full actuator range]."""

    def __post_init__(self) -> None:
        if not len(self.columns) == len(self.divisors) == len(self.weights):
            raise ValueError("columns, divisors and weights must have one entry per column")

    @property
    def bank(self) -> feat.ResonatorBank | None:
        if not self.resonator_hz:
            return None
        return feat.ResonatorBank(self.resonator_hz, self.resonator_pole, self.step_ms)

    def raw_coefficient(self, column: str) -> float:
        """w / divisor of ``column``: the weight on its raw (unscaled) value."""
        i = self.columns.index(column)
        return self.weights[i] / self.divisors[i]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ControllerSpec:
        return cls(
            columns=tuple(data["columns"]),
            divisors=tuple(float(v) for v in data["divisors"]),
            weights=tuple(float(v) for v in data["weights"]),
            bias=float(data["bias"]),
            resonator_hz=tuple(float(v) for v in data["resonator_hz"]),
            resonator_pole=float(data["resonator_pole"]),
            step_ms=float(data["step_ms"]),
            fill_bins=int(data["fill_bins"]),
            latency_steps=int(data["latency_steps"]),
            setpoint=float(data.get("setpoint", 1.0)),
            clip=float(data.get("clip", 1.0)),
        )


def column_divisors(columns: Sequence[str], bank: feat.ResonatorBank | None) -> list[float]:
    """The divisor of each column, as ``features.feature_vector`` scales it."""
    taps = {} if bank is None else dict(zip(bank.columns(), _pairs(bank.divisors())))
    return [feat.FEATURE_SCALES[c] if c in feat.FEATURE_SCALES else taps[c] for c in columns]


def _pairs(values: list[float]) -> list[float]:
    return [v for v in values for _ in range(2)]


def linear_spec(
    weights: Sequence[float],
    bias: float,
    feature_names: Sequence[str],
    bank: feat.ResonatorBank | None,
    *,
    step_ms: float,
    fill_bins: int,
    latency_steps: int,
) -> ControllerSpec:
    """The spec of ``a = w . feature_vector(names) + b`` (a linear actor or PID+R)."""
    columns = feat.feature_columns(feature_names, bank)
    if len(weights) != len(columns):
        raise ValueError(f"{len(weights)} weights for the {len(columns)} columns {columns}")
    return ControllerSpec(
        columns=tuple(columns),
        divisors=tuple(column_divisors(columns, bank)),
        weights=tuple(float(w) for w in weights),
        bias=float(bias),
        resonator_hz=() if bank is None else tuple(bank.hz),
        resonator_pole=0.0 if bank is None else bank.pole,
        step_ms=step_ms,
        fill_bins=fill_bins,
        latency_steps=latency_steps,
    )


def pid_spec(
    gains: PidGains, *, step_ms: float, fill_bins: int, latency_steps: int
) -> ControllerSpec:
    """The PID ``K_P e + K_I sum e + K_D (e_t - e_{t-1})`` as a linear controller on P, I, D."""
    return linear_spec(
        pid_feature_weights(gains, PID_FEATURES),
        0.0,
        PID_FEATURES,
        None,
        step_ms=step_ms,
        fill_bins=fill_bins,
        latency_steps=latency_steps,
    )
