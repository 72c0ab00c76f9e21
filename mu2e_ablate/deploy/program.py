"""The exported step as a program: which state words it keeps and which sums of products
it computes, with float coefficients, in the chosen realisation of the resonators.

One observation of the monitor's sample x (``observe``), then one command (``command``):

1. ``live`` = (samples seen >= fill_bins); the error e = x - setpoint when live, else 0;
   the rate = x when live, else 0; ``over``/``counted`` count the live samples with x >= 1.
2. Each resonator's new state from its old state and the new e (``Dot`` per state word).
3. The integrator I = I + e.
4. prev_e, e, prev_rate, rate move on.
5. The derived signals: D = e - prev_e, CD = rate - prev_rate, Over1 = over / counted.
6. The command a = clip(sum_i k_i s_i + b): one ``Dot`` over the signals with the weights
   on raw values (k_i = w_i / divisor_i); Act, the previous command, is one of them.

The resonator r_t = c1 r_{t-1} - rho^2 r_{t-2} + e_t (c1 = 2 rho cos w, w = 2 pi f dt) has
two realisations, chosen by ``deploy.realisation``:

- ``direct``: the states r_t, r_{t-1} themselves, coefficients c1 and -rho^2. The state's
  gain at its line is 1 / (2 (1 - rho) sin w) (2,650 at 60 Hz and rho = 0.995) and a
  rounding of c1 by d moves the pole's angle by d / (2 rho sin w): both grow as 1 / sin w
  for the low lines.
- ``coupled`` (the normal form): u_t = a u_{t-1} - b v_{t-1} + e_t, v_t = b u_{t-1} +
  a v_{t-1} with a = rho cos w, b = rho sin w; the same poles rho e^{+-jw}. With zero
  initial states r_t = u_t + (a / b) v_t and r_{t-1} = v_t / b exactly, so the actor's
  weights (w_a, w_b) on (r_t, r_{t-1}) become (w_a, (a w_a + w_b) / b) on (u, v). Its
  states' gain is about 1 / (2 (1 - rho)) (100) at every line, and a rounding of a or b by d
  moves the pole by at most d, whatever w.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mu2e_ablate.deploy.spec import ControllerSpec

REALISATIONS: tuple[str, ...] = ("direct", "coupled")

INPUTS = ("x", "e", "prev_e", "rate", "prev_rate")
"""Signals in the input's format (the monitor's sample and what is made of it exactly)."""
DERIVED = ("D", "CD", "Over1")
"""Signals computed at command time from the state words."""


@dataclass(frozen=True)
class Term:
    """coefficient x signal in a sum; ``coefficient`` None: the signal itself (no multiply)."""

    signal: str
    coefficient: float | None


@dataclass(frozen=True)
class Dot:
    """``target`` = sum of ``terms`` + ``constant``."""

    target: str
    terms: tuple[Term, ...]
    constant: float = 0.0

    @property
    def multiplies(self) -> int:
        return sum(t.coefficient is not None for t in self.terms)


@dataclass(frozen=True)
class Resonator:
    """One resonator: its state words and the dots that update them (from the old words)."""

    hz: float
    states: tuple[str, str]
    updates: tuple[Dot, Dot]


@dataclass(frozen=True)
class Program:
    """The step of a ``ControllerSpec`` in one realisation (float coefficients)."""

    spec: ControllerSpec
    realisation: str
    resonators: tuple[Resonator, ...]
    integrator: Dot | None
    """I = I + e, when a term reads I."""
    output: Dot
    """The command before the clip."""

    @property
    def signals(self) -> tuple[str, ...]:
        """Every signal the output reads."""
        return tuple(t.signal for t in self.output.terms)

    def reads(self, name: str) -> bool:
        return name in self.signals

    @property
    def state_words(self) -> tuple[str, ...]:
        """The words kept from one step to the next."""
        words = ["e"]
        if self.reads("D"):
            words.append("prev_e")
        if self.reads("CD"):
            words += ["rate", "prev_rate"]
        if self.integrator is not None:
            words.append("I")
        if self.reads("Over1"):
            words += ["over", "counted"]
        if self.reads("act"):
            words.append("act")
        words += [s for r in self.resonators for s in r.states]
        return tuple(words)


def _omega(hz: float, step_ms: float) -> float:
    return 2.0 * math.pi * hz * step_ms * 1e-3


def build_program(spec: ControllerSpec, realisation: str = "direct") -> Program:
    """The program of ``spec``; columns with weight 0 are left out (no multiply)."""
    if realisation not in REALISATIONS:
        raise ValueError(f"realisation {realisation!r}: accepted one of {list(REALISATIONS)}")
    signal_of = {"P": "e", "I": "I", "D": "D", "Act": "act", "CD": "CD", "Over1": "Over1"}
    terms: list[Term] = []
    for column in spec.columns:
        if column in signal_of and spec.raw_coefficient(column) != 0.0:
            terms.append(Term(signal_of[column], spec.raw_coefficient(column)))
    resonators = []
    rho = spec.resonator_pole
    for k, hz in enumerate(spec.resonator_hz):
        w = _omega(hz, spec.step_ms)
        tag = f"{hz:g}"
        w_now = spec.raw_coefficient(f"R{tag}a")
        w_prev = spec.raw_coefficient(f"R{tag}b")
        if w_now == 0.0 and w_prev == 0.0:
            continue  # a resonator nothing reads (PID+R's start) costs nothing
        if realisation == "direct":
            now, prev = f"r{k}", f"r{k}p"
            c1, c2 = 2.0 * rho * math.cos(w), rho * rho
            updates = (
                Dot(now, (Term(now, c1), Term(prev, -c2), Term("e", None))),
                Dot(prev, (Term(now, None),)),
            )
            weights = ((now, w_now), (prev, w_prev))
        else:
            now, prev = f"u{k}", f"v{k}"
            a, b = rho * math.cos(w), rho * math.sin(w)
            updates = (
                Dot(now, (Term(now, a), Term(prev, -b), Term("e", None))),
                Dot(prev, (Term(now, b), Term(prev, a))),
            )
            weights = ((now, w_now), (prev, (a * w_now + w_prev) / b))
        resonators.append(Resonator(hz, (now, prev), updates))
        terms += [Term(name, value) for name, value in weights if value != 0.0]
    return Program(
        spec=spec,
        realisation=realisation,
        resonators=tuple(resonators),
        integrator=Dot("I", (Term("I", None), Term("e", None)))
        if any(t.signal == "I" for t in terms)
        else None,
        output=Dot("command", tuple(terms), spec.bias),
    )
