"""The cost of one control step of an exported controller: multiplies, adds, divides and
state words, and an estimated latency on an FPGA.

The latency model (docs/deployment.md): every multiply has a DSP block of its own and
takes one clock cycle, pipelined; a sum of n terms is an adder tree of ceil(log2 n)
cycles; rounding and saturation one cycle; Over1's division a radix-2 divider of one
cycle per bit of its word, in parallel with the resonators. The stages in order: register
the sample (1), the error (1), the resonators and the integrator (one sum each, in
parallel), the command's sum, its rounding and clip. ``serial_cycles`` is the other end:
one DSP for every multiply of the step, one per cycle, plus the same tail.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from mu2e_ablate.deploy.plan import FixedPlan
from mu2e_ablate.deploy.program import Dot

CLOCK_MHZ = 250.0
"""The clock the latency is stated at [MHz] (a mid-range FPGA's DSP fabric)."""


@dataclass(frozen=True)
class StepCost:
    """Operations per control step and the latency estimate."""

    multiplies: int
    adds: int
    divides: int
    state_words: int
    pipelined_cycles: int
    serial_cycles: int
    clock_mhz: float
    pipelined_ns: float
    serial_ns: float
    loop_period_us: float
    """The control step it must fit in [us]."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _tree(n: int) -> int:
    return math.ceil(math.log2(n)) if n > 1 else 0


def _sum_cycles(d: Dot) -> int:
    """Multiply (if any), adder tree over terms and constant, round and saturate."""
    n = len(d.terms) + (1 if d.constant else 0)
    return (1 if d.multiplies else 0) + _tree(n) + 1


def _adds(d: Dot) -> int:
    return max(len(d.terms) + (1 if d.constant else 0) - 1, 0)


def step_cost(plan: FixedPlan, clock_mhz: float = CLOCK_MHZ) -> StepCost:
    """The cost of ``plan``'s step."""
    program = plan.program
    middle = [d for r in program.resonators for d in r.updates]
    if program.integrator is not None:
        middle.append(program.integrator)
    output = program.output
    reads = set(program.signals)
    multiplies = sum(d.multiplies for d in middle) + output.multiplies
    adds = 1 + sum(_adds(d) for d in middle) + _adds(output)  # 1: e = x - setpoint
    adds += ("D" in reads) + ("CD" in reads) + 2 * ("Over1" in reads)  # differences, counters
    divides = int("Over1" in reads)
    stage = max([_sum_cycles(d) for d in middle], default=0)
    if divides:
        stage = max(stage, plan.words.data_bits)
    tail = _sum_cycles(output) + 1  # + the clip
    pipelined = 2 + stage + tail
    serial = (
        2 + multiplies + _tree(len(output.terms) + 1) + 2 + (plan.words.data_bits if divides else 0)
    )
    period_ns = 1e3 / clock_mhz
    return StepCost(
        multiplies=multiplies,
        adds=adds,
        divides=divides,
        state_words=len(program.state_words),
        pipelined_cycles=pipelined,
        serial_cycles=serial,
        clock_mhz=clock_mhz,
        pipelined_ns=pipelined * period_ns,
        serial_ns=serial * period_ns,
        loop_period_us=program.spec.step_ms * 1e3,
    )
