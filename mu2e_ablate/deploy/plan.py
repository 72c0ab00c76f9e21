"""A ``Program`` in fixed point: the format of every signal, every coefficient as an integer
of its own format, and the binary point of every sum (``FixedPlan``).

The rules (docs/deployment.md):

- The monitor's sample x, and e, D, CD made of it, are ``Q(data_bits, data_bits - 1 -
  input_int_bits)``: x in [-4, 4) by default. The command and Act are ``Q(data_bits,
  data_bits - 2)``, [-2, 2) before the clip to [-1, 1]; Over1 is ``Q(data_bits,
  data_bits - 2)`` too.
- The integrator and each resonator state take the binary point their measured range
  (``ranges``: the float step's peak on the record's training spills) needs, with
  ``headroom_bits`` more: the state's dynamic range decides its fraction bits.
- Every coefficient keeps all ``coef_bits`` of its word significant (its own binary point,
  ``formats.coefficient_format``): a weight of 1e-4 keeps as many significant bits as one
  of 0.5.
- A sum is formed in an accumulator of ``acc_bits`` whose binary point is the finest of its
  products' (no rounding) unless the worst case over its inputs' full ranges would then
  overflow: then as fine as that allows, and the finer products are rounded into it. So no
  sum can overflow, whatever the inputs, and the order of the terms does not matter.
- The result is rounded (``rounding``) to its target's format and saturated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from mu2e_ablate.deploy.formats import (
    ROUNDINGS,
    QFormat,
    coefficient_format,
    int_bits_for,
    signal_format,
)
from mu2e_ablate.deploy.program import INPUTS, Dot, Program


@dataclass(frozen=True)
class WordLengths:
    """The word lengths and rounding of a fixed-point build (``deploy`` config section)."""

    data_bits: int = 18
    """Input, state and output words [bits, sign included] (18: an FPGA DSP multiplier's input)."""
    coef_bits: int = 18
    """Coefficient words [bits]."""
    acc_bits: int = 48
    """Accumulator words [bits] (48: a DSP block's accumulator)."""
    rounding: str = "half_up"
    """``half_up`` or ``truncate`` (toward -inf)."""
    headroom_bits: int = 1
    """Extra integer bits of a state word over its measured peak (each doubles the range)."""
    input_int_bits: int = 3
    """Integer bits of the input word, sign included: x in [-2^(n-1), 2^(n-1))."""
    output_int_bits: int = 2
    """Integer bits of the command word, sign included (2: [-2, 2) before the clip)."""

    def __post_init__(self) -> None:
        for name in ("data_bits", "coef_bits", "acc_bits"):
            bits = getattr(self, name)
            if not 4 <= bits <= 128:
                raise ValueError(f"{name}={bits}: accepted an integer in [4, 128]")
        if self.rounding not in ROUNDINGS:
            raise ValueError(f"rounding={self.rounding!r}: accepted one of {list(ROUNDINGS)}")
        for name in ("input_int_bits", "output_int_bits"):
            if not 1 <= getattr(self, name) < self.data_bits:
                raise ValueError(f"{name}={getattr(self, name)}: accepted [1, data_bits)")

    @property
    def wide(self) -> bool:
        """Whether a word or product needs more than int64 (Python integers, __int128 in C)."""
        return self.data_bits > 32 or self.coef_bits > 32 or self.acc_bits > 62


@dataclass(frozen=True)
class FixedTerm:
    signal: str
    code: int | None
    """The coefficient's integer (None: the signal itself)."""
    frac: int
    """The coefficient's fraction bits (0 for the signal itself)."""
    shift: int
    """Right shift from the product's binary point to the accumulator's (< 0: left)."""


@dataclass(frozen=True)
class FixedDot:
    target: str
    terms: tuple[FixedTerm, ...]
    acc_frac: int
    constant: int
    """The constant's integer at ``acc_frac``."""
    out: QFormat
    """The target's format."""

    @property
    def out_shift(self) -> int:
        return self.acc_frac - self.out.frac


@dataclass(frozen=True)
class FixedPlan:
    """Every integer of a fixed-point build of ``program``."""

    program: Program
    words: WordLengths
    formats: dict[str, QFormat]
    resonator_updates: tuple[tuple[FixedDot, FixedDot], ...]
    integrator: FixedDot | None
    output: FixedDot
    one_in: int
    """The setpoint in the input's format."""
    clip: int
    """The clip in the output's format."""
    ranges: dict[str, float] = field(default_factory=dict)

    def describe(self) -> dict[str, Any]:
        """Every number of the build, for controller.json."""

        def dot(d: FixedDot) -> dict[str, Any]:
            return {
                "target": d.target,
                "acc_frac": d.acc_frac,
                "constant": d.constant,
                "out": d.out.spec(),
                "terms": [
                    {"signal": t.signal, "code": t.code, "frac": t.frac, "shift": t.shift}
                    for t in d.terms
                ],
            }

        return {
            "words": self.words.__dict__,
            "formats": {k: v.spec() for k, v in self.formats.items()},
            "setpoint_code": self.one_in,
            "clip_code": self.clip,
            "resonator_updates": [[dot(a), dot(b)] for a, b in self.resonator_updates],
            "integrator": None if self.integrator is None else dot(self.integrator),
            "output": dot(self.output),
            "measured_peaks": self.ranges,
        }


def fixed_plan(program: Program, ranges: dict[str, float], words: WordLengths) -> FixedPlan:
    """The fixed-point build of ``program`` with state words sized by ``ranges``
    (peak |value| of each state word on representative spills)."""
    w = words
    inp = QFormat(w.data_bits, w.data_bits - w.input_int_bits)
    out = QFormat(w.data_bits, w.data_bits - w.output_int_bits)
    formats = {name: inp for name in INPUTS + ("D", "CD")}
    formats["Over1"] = out
    formats["act"] = out
    if program.integrator is not None:
        formats["I"] = signal_format(ranges.get("I", 0.0), w.data_bits, w.headroom_bits)
    for res in program.resonators:
        for state in res.states:
            formats[state] = signal_format(ranges.get(state, 0.0), w.data_bits, w.headroom_bits)

    def fix(d: Dot, target: QFormat) -> FixedDot:
        coded: list[tuple[str, int | None, int, int]] = []
        worst = abs(d.constant)
        for t in d.terms:
            sig = formats[t.signal]
            span = math.ldexp(1.0, sig.int_bits - 1)  # the signal's full range
            if t.coefficient is None:
                coded.append((t.signal, None, 0, sig.frac))
                worst += span
            else:
                cf = coefficient_format(t.coefficient, w.coef_bits)
                code = cf.code(t.coefficient)
                coded.append((t.signal, code, cf.frac, cf.frac + sig.frac))
                worst += abs(math.ldexp(code, -cf.frac)) * span
        finest = max(frac for *_, frac in coded) if coded else target.frac
        # Room for the worst case and for the rounding of each term (half an LSB each).
        slack = math.ceil(math.log2(len(coded) + 1))
        acc_frac = min(finest, w.acc_bits - int_bits_for(worst, 0) - slack)
        terms = tuple(FixedTerm(s, c, f, pf - acc_frac) for s, c, f, pf in coded)
        constant = math.floor(math.ldexp(d.constant, acc_frac) + 0.5)
        return FixedDot(d.target, terms, acc_frac, constant, target)

    updates = tuple(
        (fix(r.updates[0], formats[r.states[0]]), fix(r.updates[1], formats[r.states[1]]))
        for r in program.resonators
    )
    integrator = None if program.integrator is None else fix(program.integrator, formats["I"])
    return FixedPlan(
        program=program,
        words=w,
        formats=formats,
        resonator_updates=updates,
        integrator=integrator,
        output=fix(program.output, out),
        one_in=inp.code(program.spec.setpoint),
        clip=out.code(program.spec.clip),
        ranges=dict(ranges),
    )
