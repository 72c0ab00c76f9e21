"""No sum of an exported step needs more bits than its plan's accumulator, and the emulation
refuses one that does.

Every controller kind is driven open loop at its input's rails (the sample word held at its
lowest or highest code, alternating between them, as square waves at each resonator's line,
and at random between them) for a whole spill, which pushes the integrator and every
resonator state to the rails of its word. The emulation in ``audit`` mode forms every
partial sum in Python integers and records the widest; each must fit the plan's
``acc_bits`` (and ``plan.acc_bound``, the bound ``fixed_plan`` proves), and the same plan
with an accumulator one bit narrower than the widest sum must raise ``AccumulatorOverflow``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_deploy import ranged_plan, state_specs, words

from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.deploy.emulate import FixedStep
from mu2e_ablate.deploy.formats import AccumulatorOverflow, signed_bits
from mu2e_ablate.deploy.plan import acc_bound

SPILL = 430
"""Steps of a spill of ``sim=mu2e``."""

CASES = [
    ("pid", "direct"),
    ("pid_act", "direct"),
    ("cd_over1", "direct"),
    ("pid_act_res", "direct"),
    ("pid_act_res", "coupled"),
    ("every", "direct"),
    ("every", "coupled"),
]


@pytest.fixture(scope="module")
def sim():
    return load_sim_config("mu2e", dtype="float64")


@pytest.fixture(scope="module")
def specs(sim):
    return state_specs(sim)


def rail_drives(plan, step_ms: float) -> np.ndarray:
    """(B, SPILL) sample words at the input's rails: held low, held high, alternating,
    a square wave at each resonator's line (both phases), and random rails."""
    x = plan.formats["x"]
    t = np.arange(SPILL)
    rows = [np.full(SPILL, x.lo), np.full(SPILL, x.hi), np.where(t % 2, x.hi, x.lo)]
    for res in plan.program.resonators:
        wave = np.cos(2 * math.pi * res.hz * step_ms * 1e-3 * t) >= 0
        rows += [np.where(wave, x.hi, x.lo), np.where(wave, x.lo, x.hi)]
    rows.append(np.where(np.random.default_rng(0).random(SPILL) < 0.5, x.lo, x.hi))
    return np.stack(rows)


def drive(plan, codes: np.ndarray, audit: bool = True) -> tuple[FixedStep, dict[str, int]]:
    """Run ``plan``'s emulation on the (B, SPILL) words ``codes`` with every word a Python
    integer; the emulation and the peak |word| of each state word."""
    step = FixedStep(plan, audit=audit)
    step.dtype = object  # every sum exact in Python integers, whatever its width
    step.reset(codes.shape[0])
    peaks: dict[str, int] = {}
    for t in range(SPILL):
        step.command()
        step.observe(codes[:, t].astype(object))
        for name in ("I", *(s for r in plan.program.resonators for s in r.states)):
            if name in plan.formats:
                peaks[name] = max(peaks.get(name, 0), max(abs(int(v)) for v in step.v[name]))
    return step, peaks


@pytest.mark.parametrize("acc_bits", [48, 36])
@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(c))
def test_no_sum_at_the_rails_leaves_the_accumulator_and_one_bit_less_does(
    sim, specs, case, acc_bits
):
    name, realisation = case
    plan = ranged_plan(
        sim, specs[name], realisation, dataclasses.replace(words(18), acc_bits=acc_bits)
    )
    codes = rail_drives(plan, sim.step_ms)
    step, peaks = drive(plan, codes)
    # The integrator and every resonator are driven to their rails (of a coupled pair, the
    # narrower word's rail bounds the rotation, so one of the two words reaches its rail).
    assert "I" not in plan.formats or peaks["I"] >= plan.formats["I"].hi
    for res in plan.program.resonators:
        assert any(peaks[s] >= plan.formats[s].hi for s in res.states), (res.hz, peaks)
    # Every dot's widest partial sum fits its proved bound, which fits the accumulator.
    assert set(step.acc_used) == {d.target for d in plan.dots}
    for d in plan.dots:
        bound = signed_bits(acc_bound(d, plan.formats, plan.words.rounding))
        assert step.acc_used[d.target] <= bound <= acc_bits, (d.target, step.acc_used, bound)
        # ... and the proof is no wider than the rails need, to 2 bits (the bound sets every
        # word at its rail with the worst sign at once; Over1 and Act never reach theirs).
        assert step.acc_used[d.target] >= bound - 2, (d.target, step.acc_used, bound)
    # An accumulator one bit narrower than the widest sum: the emulation refuses the step.
    widest = max(step.acc_used.values())
    narrow = dataclasses.replace(plan, words=dataclasses.replace(plan.words, acc_bits=widest - 1))
    with pytest.raises(AccumulatorOverflow, match=f"reached {widest} bits"):
        drive(narrow, codes, audit=False)  # unaudited: the dots the plan no longer proves


def test_an_accumulator_limited_sum_keeps_the_plans_reserve_and_no_more(sim, specs):
    """At the narrowest accumulator accepted (a product's width, 36 bits for 18-bit words)
    the sums are formed coarser than their products, as fine as the plan's rule allows: the
    proved bound leaves exactly ceil(log2(n + 1)) bits of the accumulator free for n terms
    (the plan's reserve for the terms' roundings)."""
    plan = ranged_plan(sim, specs["every"], "coupled", dataclasses.replace(words(18), acc_bits=36))
    limited = 0
    for d in plan.dots:
        finest = max(t.frac + plan.formats[t.signal].frac for t in d.terms)
        if d.acc_frac == finest:
            continue
        limited += 1
        bound = signed_bits(acc_bound(d, plan.formats, plan.words.rounding))
        reserve = math.ceil(math.log2(len(d.terms) + 1))
        assert 36 - bound == reserve, (d.target, bound, reserve)
    assert limited == 11  # the ten resonator states and the command


def test_a_plan_whose_sums_could_overflow_is_refused(sim, specs, monkeypatch):
    """``fixed_plan`` proves its accumulator in integers: binary points chosen 6 bits too
    fine (the worst case under-estimated 64-fold) are refused, naming the sum and the width."""
    import mu2e_ablate.deploy.plan as plan_module

    real = plan_module.int_bits_for
    monkeypatch.setattr(plan_module, "int_bits_for", lambda m, h: real(m, h) - 6)
    with pytest.raises(ValueError, match=r"the sum command can reach \d+ bits: accepted an "):
        ranged_plan(sim, specs["pid"], "direct", dataclasses.replace(words(18), acc_bits=36))
