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

``fixed_plan`` proves the accumulator's width, in integers: every signal is held in its word
(saturated or clipped), ``shift_round`` is monotone, so |constant| + the sum over the terms of
the largest |rounded product| at either end of the signal's word, + the half LSB the result's
rounding adds, bounds every partial sum of a dot (``acc_bound``); a plan whose bound needs
more than ``acc_bits`` is refused. ``step_section`` writes the step, operation by operation,
for controller.json (docs/deployment.md, "The step section").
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
    shift_round,
    signal_format,
    signed_bits,
)
from mu2e_ablate.deploy.program import INPUTS, Dot, Program
from mu2e_ablate.errors import ExportError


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


def acc_bound(d: FixedDot, formats: dict[str, QFormat], rounding: str) -> int:
    """The largest |partial sum| of ``d`` over every input in its word [accumulator LSBs]:
    |constant| + sum over the terms of the largest |shift_round(signal * code)| at either
    end of the signal's word (the rounding is monotone), + the half LSB of the result's
    rounding (``half_up``: added in the accumulator before the shift)."""
    bound = abs(d.constant)
    for t in d.terms:
        sig, code = formats[t.signal], 1 if t.code is None else t.code
        bound += max(abs(shift_round(end * code, t.shift, rounding)) for end in (sig.lo, sig.hi))
    if d.out_shift > 0 and rounding == "half_up":
        bound += 1 << (d.out_shift - 1)
    return bound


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

    @property
    def dots(self) -> tuple[FixedDot, ...]:
        """Every sum of the step, in the order computed (resonators, integrator, command)."""
        middle = [d for pair in self.resonator_updates for d in pair]
        return (*middle, *([self.integrator] if self.integrator else []), self.output)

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
        fixed = FixedDot(d.target, terms, acc_frac, constant, target)
        need = signed_bits(acc_bound(fixed, formats, w.rounding))
        if need > w.acc_bits:  # the float worst case above is meant to make this impossible
            raise ExportError(  # a build C cannot hold: the command's one line, not a traceback
                f"the sum {d.target} can reach {need} bits: accepted an accumulator of "
                f"acc_bits >= {need} (acc_bits={w.acc_bits})"
            )
        return fixed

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


# --------------------------------------------------------------- controller.json's step


OPERATIONS = {
    "gate": "target = 1 if counter >= fill_bins else 0; then counter = counter + 1",
    "sub": "target = sat(a - b, saturate_bits) (b a word's name or an integer); "
    "with gate: 0 when the gate is 0",
    "copy": "target = a; with gate: 0 when the gate is 0",
    "count": "target = target + 1 when the gate is 1 (and, with if_ge [a, b], a >= b)",
    "ratio": "target = floor(num * 2^frac / max(den, 1))",
    "dot": "acc = constant; for each term in order: acc = acc + shift_round(signal * code, "
    "shift) (code null: the signal itself); every partial sum, and acc + 2^(out_shift-1) "
    "under half_up, fits acc_bound_bits <= acc_bits signed; "
    "target = sat(shift_round(acc, out_shift), saturate_bits)",
    "clip": "target = min(max(a, lo), hi)",
}
"""What each operation of the ``step`` section does (integers; ``sat``, ``shift_round``:
the section's ``saturate`` and ``rounding``)."""


def _dot_op(
    plan: FixedPlan, d: FixedDot, float_dot: Dot, target: str, reads: dict[str, str]
) -> dict[str, Any]:
    """One ``dot`` operation: its terms in order, each with its coefficient's code, the
    shift that rounds its product into the accumulator, and the float it stands for."""
    return {
        "op": "dot",
        "target": target,
        "constant": d.constant,
        "terms": [
            {
                "signal": reads.get(t.signal, t.signal),
                "code": t.code,
                "frac": t.frac,
                "shift": t.shift,
                "coefficient": ft.coefficient,
            }
            for t, ft in zip(d.terms, float_dot.terms)
        ],
        "acc_frac": d.acc_frac,
        "acc_bits": plan.words.acc_bits,
        "acc_bound_bits": signed_bits(acc_bound(d, plan.formats, plan.words.rounding)),
        "out_shift": d.out_shift,
        "saturate_bits": d.out.bits,
        "out": d.out.spec(),
    }


def _observe_ops(plan: FixedPlan) -> list[dict[str, Any]]:
    """The operations of one sample x, in ``FixedStep.observe``'s order."""
    program, bits = plan.program, plan.words.data_bits
    # The updates read the new error (``e_new``), the old state words, as the C's locals.
    reads = {"e": "e_new"}
    ops: list[dict[str, Any]] = [
        {"op": "gate", "target": "live", "counter": "n", "fill_bins": program.spec.fill_bins},
        {
            "op": "sub",
            "target": "e_new",
            "a": "x",
            "b": plan.one_in,
            "saturate_bits": bits,
            "gate": "live",
        },
        {"op": "copy", "target": "rate_new", "a": "x", "gate": "live"},
        {"op": "count", "target": "counted", "gate": "live"},
        {"op": "count", "target": "over", "gate": "live", "if_ge": ["x", plan.one_in]},
    ]
    for res, dots in zip(program.resonators, plan.resonator_updates):
        for state, d, fd in zip(res.states, res.updates, dots):
            ops.append(_dot_op(plan, fd, d, f"{state}_new", reads))
        ops += [{"op": "copy", "target": state, "a": f"{state}_new"} for state in res.states]
    if program.integrator is not None and plan.integrator is not None:
        ops.append(_dot_op(plan, plan.integrator, program.integrator, "I", reads))
    for old, new in (("prev_e", "e"), ("e", "e_new"), ("prev_rate", "rate"), ("rate", "rate_new")):
        ops.append({"op": "copy", "target": old, "a": new})
    return ops


def _command_ops(plan: FixedPlan) -> list[dict[str, Any]]:
    """The operations of one command, in ``FixedStep.command``'s order."""
    program, bits = plan.program, plan.words.data_bits
    ops: list[dict[str, Any]] = []
    if program.reads("D"):
        ops.append({"op": "sub", "target": "D", "a": "e", "b": "prev_e", "saturate_bits": bits})
    if program.reads("CD"):
        ops.append(
            {"op": "sub", "target": "CD", "a": "rate", "b": "prev_rate", "saturate_bits": bits}
        )
    if program.reads("Over1"):
        ops.append(
            {
                "op": "ratio",
                "target": "Over1",
                "num": "over",
                "den": "counted",
                "frac": plan.formats["Over1"].frac,
            }
        )
    ops.append(_dot_op(plan, plan.output, program.output, "command", {}))
    ops.append({"op": "clip", "target": "act", "a": "command", "lo": -plan.clip, "hi": plan.clip})
    return ops


def step_section(plan: FixedPlan) -> dict[str, Any]:
    """controller.json's ``step``: the fixed-point step as operations on named integers,
    in order, enough to reimplement it bit for bit (docs/deployment.md, "The step section")."""
    program, w = plan.program, plan.words
    inp = plan.formats["x"]
    names: dict[str, QFormat] = dict(plan.formats)
    names.update({"e_new": inp, "rate_new": inp, "command": plan.formats["act"]})
    for res in program.resonators:
        names.update({f"{s}_new": plan.formats[s] for s in res.states})
    # Every word read before it is written in a step (FixedStep.reset's), 0 at a spill's start.
    state = ["n", "counted", "over", "e", "prev_e", "rate", "prev_rate", "act"]
    state += ["I"] * (program.integrator is not None) + [
        s for r in program.resonators for s in r.states
    ]
    # [v, s, shift_round(v, s)] by the emulation's own function: the negative cases settle
    # which way a tie and a truncation go.
    examples = [
        [v, s, int(shift_round(v, s, w.rounding))] for s in (1, 2) for v in (-5, -3, -2, -1, 1, 3)
    ]
    return {
        "sequence": {
            "init": "every state word 0",
            "first": "command",
            "per_sample": ["observe", "command"],
        },
        "input": {
            "signal": "x",
            "format": inp.spec(),
            "code": "min(max(floor(x * 2^frac + 1/2), -2^(bits-1)), 2^(bits-1) - 1)",
        },
        "result": "act",
        "rounding": {
            "rule": w.rounding,
            "shift_round": "s > 0: half_up floor((v + 2^(s-1)) / 2^s), truncate floor(v / 2^s), "
            "floor toward -infinity for negative v too; s <= 0: v * 2^(-s) exactly",
            "examples": examples,
        },
        "saturate": "sat(v, bits) = min(max(v, -2^(bits-1)), 2^(bits-1) - 1)",
        "operations": OPERATIONS,
        "state": state,
        "formats": {k: v.spec() for k, v in sorted(names.items())},
        "observe": _observe_ops(plan),
        "command": _command_ops(plan),
    }
