"""The exported step run in numpy on B spills at once: in float64 (``FloatStep``, the C
float build's arithmetic and the reference of every loss) and bit for bit in fixed point
(``FixedStep``, the C fixed build's integers), and either one in the loop with the
simulator (``closed_loop``).

Both follow the order of ``program``'s module docstring term by term, so the float step
is the float C and the fixed step is the fixed C (``check.c`` holds the latter to the bit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.deploy.formats import AccumulatorOverflow, saturate, shift_round, signed_bits
from mu2e_ablate.deploy.plan import FixedDot, FixedPlan, acc_bound
from mu2e_ablate.deploy.program import Dot, Program
from mu2e_ablate.sim import Disturbance, ReducedSpillModel, make_model
from mu2e_ablate.task.metrics import sdf_numpy

PEAK_SIGNALS = ("I",)
"""Besides the resonator states, the words whose peak sizes their format."""


class FloatStep:
    """The program in float64: ``reset``, then per step ``command`` and ``observe``."""

    def __init__(self, program: Program) -> None:
        self.program = program
        self.peaks: dict[str, float] = {}
        """Peak |value| of the integrator and each resonator state since construction."""

    def reset(self, batch: int) -> None:
        self.n = 0
        self.v: dict[str, np.ndarray] = {
            name: np.zeros(batch) for name in ("e", "prev_e", "rate", "prev_rate", "I", "act")
        }
        self.over = np.zeros(batch)
        self.counted = 0
        for res in self.program.resonators:
            for state in res.states:
                self.v[state] = np.zeros(batch)

    def _dot(self, dot: Dot, env: dict[str, np.ndarray]) -> np.ndarray:
        acc = np.zeros_like(env["e"])
        for t in dot.terms:
            acc = acc + (env[t.signal] if t.coefficient is None else t.coefficient * env[t.signal])
        return acc + dot.constant

    def observe(self, x: np.ndarray) -> None:
        """The monitor's samples x_t (B,) [nominal rate]."""
        spec = self.program.spec
        live = self.n >= spec.fill_bins
        self.n += 1
        x = np.asarray(x, dtype=np.float64)
        e = x - spec.setpoint if live else np.zeros_like(x)
        rate = x if live else np.zeros_like(x)
        if live:
            self.counted += 1
            self.over = self.over + (x >= 1.0)
        env = {**self.v, "e": e}
        for res in self.program.resonators:
            new = [self._dot(d, env) for d in res.updates]
            for state, value in zip(res.states, new):
                self.v[state] = value
                self._peak(state, value)
        if self.program.integrator is not None:
            self.v["I"] = self._dot(self.program.integrator, env)
            self._peak("I", self.v["I"])
        self.v["prev_e"], self.v["e"] = self.v["e"], e
        self.v["prev_rate"], self.v["rate"] = self.v["rate"], rate

    def _peak(self, name: str, value: np.ndarray) -> None:
        self.peaks[name] = max(self.peaks.get(name, 0.0), float(np.max(np.abs(value))))

    def command(self) -> np.ndarray:
        """The command of this step (B,) in [-clip, clip]; it becomes Act."""
        env = {
            **self.v,
            "D": self.v["e"] - self.v["prev_e"],
            "CD": self.v["rate"] - self.v["prev_rate"],
            "Over1": self.over / max(self.counted, 1),
        }
        clip = self.program.spec.clip
        self.v["act"] = np.clip(self._dot(self.program.output, env), -clip, clip)
        return self.v["act"]


class FixedStep:
    """The program's fixed-point build, integer for integer as the generated C.

    Every partial sum is exact (int64 while the accumulator has at most 62 bits, Python
    integers beyond). A dot whose ``plan.acc_bound`` fits ``acc_bits`` cannot overflow for
    any input (``fixed_plan`` refuses a plan with any other, so only a plan built by hand, as
    the tests build one, has others); every other dot, and every dot when ``audit``, has each
    partial sum held to ``acc_bits`` on every step, and one that leaves it raises
    ``AccumulatorOverflow``: the emulation computes at the accumulator's width, not wider."""

    def __init__(self, plan: FixedPlan, audit: bool = False) -> None:
        self.plan = plan
        self.dtype: Any = object if plan.words.wide else np.int64
        self.watched = frozenset(
            d.target
            for d in plan.dots
            if audit
            or signed_bits(acc_bound(d, plan.formats, plan.words.rounding)) > plan.words.acc_bits
        )
        """The dots whose partial sums are checked on every step (targets)."""
        self.acc_used: dict[str, int] = {}
        """Per watched dot (its target): its widest partial sum so far [bits, signed]."""

    def _zeros(self, batch: int) -> np.ndarray:
        return np.zeros(batch, dtype=np.int64).astype(self.dtype)

    def reset(self, batch: int) -> None:
        self.n = 0
        self.v: dict[str, np.ndarray] = {
            name: self._zeros(batch) for name in ("e", "prev_e", "rate", "prev_rate", "I", "act")
        }
        self.over = self._zeros(batch)
        self.counted = 0
        for res in self.plan.program.resonators:
            for state in res.states:
                self.v[state] = self._zeros(batch)

    def input_codes(self, x: np.ndarray) -> np.ndarray:
        """The monitor's samples as words of the input's format (the ADC's side)."""
        return self.plan.formats["x"].codes(x, self.dtype)

    def _dot(self, dot: FixedDot, env: dict[str, np.ndarray]) -> np.ndarray:
        rounding = self.plan.words.rounding
        parts = [self._zeros(len(env["e"])) + dot.constant]
        for t in dot.terms:
            product = env[t.signal] if t.code is None else env[t.signal] * t.code
            parts.append(shift_round(product, t.shift, rounding))
        if dot.target in self.watched:
            sums = np.cumsum(np.stack(parts), axis=0)  # every partial sum, in the terms' order
            acc = sums[-1]
            self._hold(dot, sums, acc)
        else:
            acc = sum(parts[1:], parts[0])
        return saturate(shift_round(acc, dot.out_shift, rounding), dot.out.bits)

    def _hold(self, dot: FixedDot, sums: np.ndarray, acc: np.ndarray) -> None:
        """Record the widest partial sum of ``dot`` and raise if it leaves the accumulator
        (the result's half-LSB rounding is added in the accumulator too)."""
        lo, hi = int(sums.min()), int(sums.max())
        if dot.out_shift > 0 and self.plan.words.rounding == "half_up":
            hi = max(hi, int(acc.max()) + (1 << (dot.out_shift - 1)))
        used = max(signed_bits(lo), signed_bits(hi))
        self.acc_used[dot.target] = max(self.acc_used.get(dot.target, 0), used)
        if used > self.plan.words.acc_bits:
            raise AccumulatorOverflow(
                f"the sum {dot.target} reached {used} bits ({lo} to {hi}) in an accumulator "
                f"of {self.plan.words.acc_bits}"
            )

    def observe(self, codes: np.ndarray) -> None:
        """The input words of the samples x_t (B,)."""
        plan, bits = self.plan, self.plan.words.data_bits
        live = self.n >= plan.program.spec.fill_bins
        self.n += 1
        codes = np.asarray(codes).astype(self.dtype)
        zero = self._zeros(len(codes))
        e = saturate(codes - plan.one_in, bits) if live else zero
        rate = codes if live else zero
        if live:
            self.counted += 1
            self.over = self.over + (codes >= plan.one_in).astype(np.int64).astype(self.dtype)
        env = {**self.v, "e": e}
        for res, dots in zip(plan.program.resonators, plan.resonator_updates):
            new = [self._dot(d, env) for d in dots]
            for state, value in zip(res.states, new):
                self.v[state] = value
        if plan.integrator is not None:
            self.v["I"] = self._dot(plan.integrator, env)
        self.v["prev_e"], self.v["e"] = self.v["e"], e
        self.v["prev_rate"], self.v["rate"] = self.v["rate"], rate

    def command(self) -> np.ndarray:
        """The command word of this step (B,), clipped; it becomes Act."""
        plan, bits = self.plan, self.plan.words.data_bits
        over1_frac = plan.formats["Over1"].frac
        env = {
            **self.v,
            "D": saturate(self.v["e"] - self.v["prev_e"], bits),
            "CD": saturate(self.v["rate"] - self.v["prev_rate"], bits),
            "Over1": (self.over * (1 << over1_frac)) // max(self.counted, 1),
        }
        q = self._dot(plan.output, env)
        self.v["act"] = np.minimum(np.maximum(q, -plan.clip), plan.clip)
        return self.v["act"]

    def command_value(self) -> np.ndarray:
        """This step's command in float [full actuator range]."""
        return self.plan.formats["act"].value(self.command())


@dataclass
class LoopTrace:
    """B spills under an exported step: each (B, n_steps)."""

    delivered: np.ndarray
    """Delivered rate [nominal rate]."""
    observed: np.ndarray
    """The monitor's samples x_t [nominal rate]."""
    command: np.ndarray
    """Commands in float [full range]."""
    sample_codes: np.ndarray | None = None
    """Input words of x_t (fixed point only)."""
    command_codes: np.ndarray | None = None
    """Command words (fixed point only)."""

    def sdf(self, fill_bins: int) -> np.ndarray:
        return sdf_numpy(self.delivered, fill_bins)


class _Plant:
    """The simulator one step at a time: compiled for the reduced model, torch otherwise."""

    def __init__(self, sim: SimConfig, disturbance: Disturbance) -> None:
        self.model = make_model(sim)
        self.disturbance = disturbance
        self.compiled: Any = None
        if type(self.model) is ReducedSpillModel:
            from mu2e_ablate.task.compiled_spills import CompiledSpills

            self.compiled = CompiledSpills(self.model, [], None, None)
            self.compiled.reset(disturbance)
        else:
            self.state = self.model.initial_state(disturbance)

    def step(self, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(delivered, observed) of one step under the clipped ``command`` (B,)."""
        if self.compiled is not None:
            out = self.compiled.step(np.asarray(command, dtype=np.float64))
            return out.delivered, out.observed
        with torch.no_grad():
            self.state, rate, obs = self.model.step(
                self.state, torch.as_tensor(command, dtype=self.model.dtype), self.disturbance
            )
        return rate.double().numpy(), obs.double().numpy()


def closed_loop(sim: SimConfig, disturbance: Disturbance, step: FloatStep | FixedStep) -> LoopTrace:
    """Whole spills of ``disturbance`` on ``sim`` under ``step`` (the plant's latency is the
    simulator's: the command of step t is applied ``sim.latency_steps`` steps later)."""
    plant = _Plant(sim, disturbance)
    batch = disturbance.batch_size
    step.reset(batch)
    fixed = isinstance(step, FixedStep)
    delivered, observed, commands, sample_codes, command_codes = [], [], [], [], []
    for _ in range(sim.n_steps):
        if isinstance(step, FixedStep):
            code = step.command()
            command_codes.append(code)
            command = np.asarray(step.plan.formats["act"].value(code), dtype=np.float64)
        else:
            command = step.command()
        rate, obs = plant.step(command)
        if isinstance(step, FixedStep):
            codes = step.input_codes(obs)
            sample_codes.append(codes)
            step.observe(codes)
        else:
            step.observe(obs)
        delivered.append(rate)
        observed.append(obs)
        commands.append(command)
    return LoopTrace(
        np.stack(delivered, 1),
        np.stack(observed, 1),
        np.stack(commands, 1),
        np.stack(sample_codes, 1) if fixed else None,
        np.stack(command_codes, 1) if fixed else None,
    )
