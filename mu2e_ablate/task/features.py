"""State features of the spill regulator: the one definition used by env, PID and tests.

The error is ``e_t = x_t - 1`` (reference 1 = nominal rate), set to 0 during the first
``fill_bins`` bins: there the monitor still fills through the transit kernel (x rises from
0) and counting that as error would wind up the integrator before the spill has begun.

| name  | definition                                   | scale (divided by)  |
|-------|----------------------------------------------|---------------------|
| P     | e_t                                          | 1                   |
| I     | sum_{s<=t} e_s                               | ``INTEGRAL_SCALE``  |
| D     | e_t - e_{t-1}                                | 1                   |
| Act   | a_{t-1}, the previous command                | 1 (in [-1, 1])      |
| CD    | x_t - x_{t-1}, zero during fill-up           | 1                   |
| Over1 | share of steps after fill-up with x_t >= 1   | 1 (in [0, 1])       |
| Res   | resonator taps r_t(f), r_{t-1}(f) per f      | ``ResonatorBank``   |

Scales make every feature order 1 on a regulated spill; a tuned PID needs K_I ~ 0.03 per
step to cancel the 60 Hz line, for which sum(e) reaches ~10.

Resonators (token ``Res``). A damped second-order resonator per frequency f of
``state.resonator_hz`` (default the mains harmonics 60, 120, 180, 360, 720 Hz) runs on
the error, with pole radius rho = ``state.resonator_pole`` and dt = ``sim.step_ms``:

    r_t = 2 rho cos(2 pi f dt) r_{t-1} - rho^2 r_{t-2} + e_t,      r = 0 before fill-up ends.

Its poles rho e^{+-j w} (w = 2 pi f dt) make it the internal model of a line at f (decay
time dt / (1 - rho) = 20 ms at rho = 0.995). The one token ``Res`` expands to 2 K columns,
``R<f>a`` = r_t(f) and ``R<f>b`` = r_{t-1}(f), frequency by frequency (``feature_columns``);
the two taps span the phase of the line, so a linear actor can apply any gain and phase.
Divisor of both taps of f: ``RESONATOR_LINE_AMPLITUDE * |H_f(e^{jw})| * state.resonator_scale``,
with |H_f(e^{jw})| the resonator's gain at its own frequency (~1 / (2 (1 - rho) sin w): 2,650
at 60 Hz, 230 at 720 Hz), so a tap divided by |H_f| is the amplitude of the error's line at f
in a 20 ms window; ``RESONATOR_LINE_AMPLITUDE`` = 0.1 is the size of that residual line
on a PID-regulated spill. Measured on 8 training spills of each of the 9 settings under the
tuned PID (steps >= 100): rms of r/|H_f| = 0.21, 0.09, 0.06, 0.08, 0.12 at 60, 120, 180,
360, 720 Hz, so the taps have rms 2.1, 0.9, 0.6, 0.8, 1.2 (max |tap| ~3.6).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from mu2e_ablate.task.kernels import Column

RESONATOR_TOKEN = "Res"
"""The feature token that expands to the 2 K resonator taps."""

FEATURE_CODES: dict[str, tuple[Column, ...]] = {
    **{c.name: (c,) for c in Column if c not in (Column.Ra, Column.Rb)},
    RESONATOR_TOKEN: (Column.Ra, Column.Rb),
}
"""Every feature name (P, I, D, Act, CD, Over1, Res), each with the codes of its columns in
the one enumeration ``kernels.Column`` (``Res``: both taps, for each resonator)."""

INTEGRAL_SCALE = 10.0
"""Divisor of the integral feature I (sum of errors)."""

FEATURE_SCALES = {"P": 1.0, "I": INTEGRAL_SCALE, "D": 1.0, "Act": 1.0, "CD": 1.0, "Over1": 1.0}
"""Divisor of each (B,)-valued feature (every name of ``FEATURE_CODES`` with one code); ``Res``
columns are scaled by their ``ResonatorBank``."""


def unknown_feature(name: object) -> KeyError:
    """The one-line refusal of a feature name outside ``FEATURE_CODES``."""
    return KeyError(f"unknown state feature {name!r}: accepted {', '.join(FEATURE_CODES)}")


def feature_code(name: str) -> Column:
    """The column code of the (B,)-valued feature ``name``.

    Raises:
        KeyError: a name outside ``FEATURE_CODES``, or ``Res`` (two columns per resonator,
            ``resonator_taps``), in one line.
    """
    codes = FEATURE_CODES.get(name)
    if codes is None:
        raise unknown_feature(name)
    if len(codes) != 1:
        raise KeyError(
            f"feature {name!r} has {len(codes)} columns per resonator: read by resonator_taps"
        )
    return codes[0]


RESONATOR_LINE_AMPLITUDE = 0.1
"""Typical residual line amplitude of the error on a PID-regulated spill (see module doc)."""


def resonator_gain(hz: float, pole: float, step_ms: float) -> float:
    """|H(e^{jw})| of r_t = 2 rho cos(w) r_{t-1} - rho^2 r_{t-2} + e_t at its own w = 2 pi f dt."""
    w = 2.0 * math.pi * hz * step_ms * 1e-3
    z = complex(math.cos(w), math.sin(w))
    return 1.0 / abs(1.0 - 2.0 * pole * math.cos(w) / z + pole * pole / (z * z))


@dataclass(frozen=True)
class ResonatorBank:
    """K damped resonators on the error: frequencies [Hz], pole radius, step [ms], scale."""

    hz: tuple[float, ...]
    pole: float
    step_ms: float
    scale: float = 1.0
    """Extra divisor on top of ``RESONATOR_LINE_AMPLITUDE * |H_f|`` (1 = the documented scale)."""

    @property
    def size(self) -> int:
        return len(self.hz)

    def feedback(self) -> list[float]:
        """2 rho cos(2 pi f dt) per resonator."""
        return [
            2.0 * self.pole * math.cos(2.0 * math.pi * f * self.step_ms * 1e-3) for f in self.hz
        ]

    def divisors(self) -> list[float]:
        """Divisor of both taps of each resonator (see module doc)."""
        return [
            RESONATOR_LINE_AMPLITUDE * self.scale * resonator_gain(f, self.pole, self.step_ms)
            for f in self.hz
        ]

    def columns(self) -> list[str]:
        return [f"R{f:g}{tap}" for f in self.hz for tap in ("a", "b")]


def resonator_bank(state_cfg, sim_cfg) -> ResonatorBank | None:
    """The bank a state config asks for (None when its features have no ``Res``)."""
    if RESONATOR_TOKEN not in state_cfg.features:
        return None
    return ResonatorBank(
        tuple(float(f) for f in state_cfg.resonator_hz),
        float(state_cfg.resonator_pole),
        float(sim_cfg.step_ms),
        float(getattr(state_cfg, "resonator_scale", 1.0)),
    )


def feature_columns(names: Sequence[str], bank: ResonatorBank | None = None) -> list[str]:
    """Column names of ``feature_vector``: ``Res`` expands to ``bank.columns()``."""
    out: list[str] = []
    for n in names:
        if n == RESONATOR_TOKEN:
            if bank is None:
                raise ValueError("feature 'Res' needs a ResonatorBank")
            out.extend(bank.columns())
        else:
            out.append(n)
    return out


@dataclass(frozen=True)
class ResonatorFilters:
    """A ``ResonatorBank`` as the tensors one step needs: feedback 2 rho cos(2 pi f dt),
    rho^2, and the divisor of both taps, each of shape (K,) or a scalar."""

    bank: ResonatorBank
    feedback: torch.Tensor
    pole_squared: float
    divisor: torch.Tensor

    @classmethod
    def of(
        cls, bank: ResonatorBank, dtype: torch.dtype, device: torch.device | str
    ) -> ResonatorFilters:
        return cls(
            bank,
            torch.tensor(bank.feedback(), dtype=dtype, device=device),
            bank.pole * bank.pole,
            torch.tensor(bank.divisors(), dtype=dtype, device=device),
        )


@dataclass
class FeatureState:
    """Running quantities behind the features of B spills (tensors of shape (B,))."""

    step: int
    error: torch.Tensor
    error_sum: torch.Tensor
    prev_error: torch.Tensor
    rate: torch.Tensor
    prev_rate: torch.Tensor
    prev_action: torch.Tensor
    over_one: torch.Tensor
    counted: int
    resonance: torch.Tensor | None = None
    """r_t of each resonator, shape (B, K) (None: no resonators)."""
    prev_resonance: torch.Tensor | None = None
    """r_{t-1}, shape (B, K)."""
    filters: ResonatorFilters | None = None
    """The resonators' constants as tensors (made once per loop, not per step)."""

    @property
    def bank(self) -> ResonatorBank | None:
        return None if self.filters is None else self.filters.bank


def initial_features(
    batch: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
    resonators: ResonatorBank | None = None,
) -> FeatureState:
    """Feature state before the first observation (with the resonators of ``resonators``)."""
    zeros = torch.zeros(batch, dtype=dtype, device=device)
    state = FeatureState(0, zeros, zeros, zeros, zeros, zeros, zeros, zeros, 0)
    if resonators is None:
        return state
    res = torch.zeros(batch, resonators.size, dtype=dtype, device=device)
    filters = ResonatorFilters.of(resonators, dtype, device)
    return replace(state, resonance=res, prev_resonance=res, filters=filters)


def observe(state: FeatureState, spill_rate: torch.Tensor, fill_bins: int) -> FeatureState:
    """Update with the observed spill rate x_t of step ``state.step``."""
    live = state.step >= fill_bins
    error = spill_rate - 1.0 if live else torch.zeros_like(spill_rate)
    rate = spill_rate if live else torch.zeros_like(spill_rate)
    over = state.over_one + (spill_rate >= 1.0).to(spill_rate.dtype) if live else state.over_one
    resonance, prev_resonance = state.resonance, state.prev_resonance
    filters = state.filters
    if filters is not None:
        assert state.resonance is not None and state.prev_resonance is not None
        resonance = (
            filters.feedback * state.resonance
            - filters.pole_squared * state.prev_resonance
            + error.unsqueeze(-1)
        )
        prev_resonance = state.resonance
    return FeatureState(
        step=state.step + 1,
        error=error,
        error_sum=state.error_sum + error,
        prev_error=state.error,
        rate=rate,
        prev_rate=state.rate,
        prev_action=state.prev_action,
        over_one=over,
        counted=state.counted + int(live),
        resonance=resonance,
        prev_resonance=prev_resonance,
        filters=filters,
    )


def act(state: FeatureState, action: torch.Tensor) -> FeatureState:
    """Record the command just issued (the next step's ``Act`` feature)."""
    return replace(state, prev_action=action)


def raw_feature(state: FeatureState, name: str) -> torch.Tensor:
    """Unscaled feature ``name`` of B spills, shape (B,) (``kernels.column_value``'s twin)."""
    code = feature_code(name)
    if code is Column.P:
        return state.error
    if code is Column.I:
        return state.error_sum
    if code is Column.D:
        return state.error - state.prev_error
    if code is Column.Act:
        return state.prev_action
    if code is Column.CD:
        return state.rate - state.prev_rate
    if code is Column.Over1:
        return state.over_one / max(state.counted, 1)
    raise unknown_feature(name)  # a code of Column with no value here: never a silent zero


def resonator_taps(state: FeatureState) -> torch.Tensor:
    """Scaled resonator columns [r_t(f1), r_{t-1}(f1), r_t(f2), ...], shape (B, 2K)."""
    if state.filters is None or state.resonance is None or state.prev_resonance is None:
        raise ValueError(
            "feature 'Res' needs the feature state built with a ResonatorBank (initial_features(..., resonators=))"
        )
    divisor = state.filters.divisor
    taps = torch.stack([state.resonance / divisor, state.prev_resonance / divisor], dim=-1)
    return taps.reshape(taps.shape[0], -1)


def scaled_feature(state: FeatureState, name: str) -> torch.Tensor:
    """Feature ``name`` of B spills divided by its scale, shape (B,)."""
    raw = raw_feature(state, name)
    scale = FEATURE_SCALES[name]
    # x / 1.0 is x to the bit: skip the division (and its autograd node) for unit scales.
    return raw if scale == 1.0 else raw / scale


def feature_vector(state: FeatureState, names: Sequence[str]) -> torch.Tensor:
    """Scaled features in the order ``names``, shape (B, len(feature_columns(names)))."""
    parts = [
        resonator_taps(state) if n == RESONATOR_TOKEN else scaled_feature(state, n).unsqueeze(-1)
        for n in names
    ]
    return torch.cat(parts, dim=-1)
