"""controller.json's ``step`` section is enough to rebuild the fixed-point step bit for bit.

``StepInterpreter`` below is a second implementation of the step written from the section
and docs/deployment.md ("The step section") alone: it uses only the JSON document and
Python integers, and imports nothing of ``mu2e_ablate`` (the module's imports are the
standard library's and pytest; the bundles it reads are built in a fixture, by the
project). On every bundle's trace.csv it must give every command word of the emulation, for
every signal kind (P, I, D, Act, CD, Over1, the resonators in both realisations), in the
loop and at the input's rails, with either rounding rule.
"""

from __future__ import annotations

import copy
import csv
import json
from pathlib import Path
from typing import Any

import pytest

# --------------------------------------------------------------- the interpreter


def shift_round(v: int, s: int, rule: str) -> int:
    """v / 2^s as an integer: floor(v / 2^s + 1/2) (half_up) or floor(v / 2^s) (truncate)
    for s > 0, floor toward -infinity for negative v too; v 2^-s for s <= 0."""
    if s <= 0:
        return v * 2 ** (-s)
    if rule == "half_up":
        return (v + 2 ** (s - 1)) // 2**s
    assert rule == "truncate", f"rounding rule {rule!r}"
    return v // 2**s


def sat(v: int, bits: int) -> int:
    return min(max(v, -(2 ** (bits - 1))), 2 ** (bits - 1) - 1)


def saturating(v: int, bits: int, target: str, seen: set[str]) -> int:
    """``sat``, noting in ``seen`` the targets it clamped."""
    if sat(v, bits) != v:
        seen.add(target)
    return sat(v, bits)


def fits(v: int, bits: int) -> bool:
    return -(2 ** (bits - 1)) <= v <= 2 ** (bits - 1) - 1


class StepInterpreter:
    """The operations of ``step`` on a dict of named Python integers."""

    def __init__(self, step: dict[str, Any]) -> None:
        self.step = step
        self.rule = step["rounding"]["rule"]
        self.env = {name: 0 for name in step["state"]}
        self.widest: dict[str, int] = {}
        """Per dot: the largest |partial sum| seen [accumulator LSBs]."""
        self.saturated: set[str] = set()
        """The targets whose saturation was reached."""

    def _read(self, operand: str | int) -> int:
        return self.env[operand] if isinstance(operand, str) else operand

    def _gated(self, op: dict[str, Any], value: int) -> int:
        return value if "gate" not in op or self.env[op["gate"]] else 0

    def _dot(self, op: dict[str, Any]) -> int:
        acc = op["constant"]
        partial = [acc]
        for t in op["terms"]:
            product = self.env[t["signal"]] * (1 if t["code"] is None else t["code"])
            acc += shift_round(product, t["shift"], self.rule)
            partial.append(acc)
        if op["out_shift"] > 0 and self.rule == "half_up":
            partial.append(acc + 2 ** (op["out_shift"] - 1))  # the rounding's addend
        # The section's claims on the accumulator: every partial sum within the proved
        # bound, and the bound within the accumulator.
        assert op["acc_bound_bits"] <= op["acc_bits"], op["target"]
        for v in partial:
            assert fits(v, op["acc_bound_bits"]), (op["target"], v, op["acc_bound_bits"])
        self.widest[op["target"]] = max(self.widest.get(op["target"], 0), *map(abs, partial))
        rounded = shift_round(acc, op["out_shift"], self.rule)
        return saturating(rounded, op["saturate_bits"], op["target"], self.saturated)

    def run(self, ops: list[dict[str, Any]]) -> None:
        env = self.env
        for op in ops:
            kind, target = op["op"], op["target"]
            if kind == "gate":
                env[target] = int(env[op["counter"]] >= op["fill_bins"])
                env[op["counter"]] += 1
            elif kind == "sub":
                difference = self._read(op["a"]) - self._read(op["b"])
                bits = op["saturate_bits"]
                env[target] = self._gated(op, saturating(difference, bits, target, self.saturated))
            elif kind == "copy":
                env[target] = self._gated(op, env[op["a"]])
            elif kind == "count":
                a, b = op.get("if_ge", (0, 0))
                env[target] += int(bool(env[op["gate"]]) and self._read(a) >= self._read(b))
            elif kind == "ratio":
                env[target] = env[op["num"]] * 2 ** op["frac"] // max(env[op["den"]], 1)
            elif kind == "dot":
                env[target] = self._dot(op)
            elif kind == "clip":
                env[target] = min(max(env[op["a"]], op["lo"]), op["hi"])
            else:
                raise AssertionError(f"operation {kind!r} is not in docs/deployment.md")

    def command(self) -> int:
        self.run(self.step["command"])
        return self.env[self.step["result"]]

    def observe(self, code: int) -> None:
        self.env[self.step["input"]["signal"]] = code
        self.run(self.step["observe"])


def input_code(x: float, fmt: dict[str, int]) -> int:
    """The input word of the sample x (the section's ``input.code``)."""
    return sat(int((x * 2 ** fmt["frac"] + 0.5) // 1), fmt["bits"])


def reproduce(
    document: dict[str, Any], trace: list[dict[str, str]], saturated: set[str] | None = None
) -> list[int]:
    """The interpreter's command words along ``trace`` (check.c's order: the first command
    before any sample, then per row the previous row's sample and the next command);
    ``saturated`` gets the targets whose saturation was reached."""
    step = document["step"]
    assert step["sequence"] == {
        "init": "every state word 0",
        "first": "command",
        "per_sample": ["observe", "command"],
    }
    interpreter = StepInterpreter(step)
    got = []
    for t, row in enumerate(trace):
        assert input_code(float(row["sample"]), step["input"]["format"]) == int(row["sample_code"])
        if t:
            interpreter.observe(int(trace[t - 1]["sample_code"]))
        got.append(interpreter.command())
    if saturated is not None:
        saturated |= interpreter.saturated
    return got


def read_bundle(directory: Path) -> tuple[dict[str, Any], list[dict[str, str]]]:
    document = json.loads((directory / "controller.json").read_text())
    with open(directory / "trace.csv", newline="") as f:
        return document, list(csv.DictReader(f))


def first_difference(got: list[int], trace: list[dict[str, str]]) -> tuple[int, int, int] | None:
    for t, (mine, row) in enumerate(zip(got, trace, strict=True)):
        if mine != int(row["command_code"]):
            return t, mine, int(row["command_code"])
    return None


# --------------------------------------------------------------- the bundles


CASES = [
    # (controller, realisation, bits, trace at the rails, rounding, accumulator bits)
    ("pid", "direct", 18, False, "half_up", 48),
    ("pid_act", "direct", 18, False, "half_up", 48),
    ("cd_over1", "direct", 18, False, "half_up", 48),
    ("cd_over1", "direct", 12, True, "truncate", 48),
    ("pid_act_res", "direct", 18, False, "half_up", 48),
    ("pid_act_res", "coupled", 18, False, "half_up", 48),
    ("every", "direct", 18, True, "half_up", 48),
    ("every", "coupled", 14, True, "truncate", 48),
    ("every", "coupled", 18, False, "half_up", 48),
    # The narrowest accumulator accepted (a product's width): the sums are formed coarser
    # than the products, which are rounded into them.
    ("every", "direct", 18, False, "half_up", 36),
    ("every", "coupled", 18, True, "half_up", 36),
]


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict[tuple, Path]:
    """One export directory per case, written by the project's ``write_bundle``."""
    from test_deploy import _export, state_specs

    from mu2e_ablate.config.presets import load_sim_config

    sim = load_sim_config("mu2e", dtype="float64")
    specs = state_specs(sim)
    out = {}
    for case in CASES:
        name, realisation, bits, rails, rounding, acc = case
        where = tmp_path_factory.mktemp(f"{name}_{realisation}_{bits}")
        out[case] = _export(
            where, sim, specs[name], realisation, bits, rails=rails, rounding=rounding, acc_bits=acc
        )
    return out


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(map(str, c)))
def test_the_step_section_alone_reproduces_every_command_word(bundles, case):
    document, trace = read_bundle(bundles[case])
    saturated: set[str] = set()
    got = reproduce(document, trace, saturated)
    assert first_difference(got, trace) is None, first_difference(got, trace)
    assert len(got) == 430
    # The section has every signal kind of its controller in it.
    kinds = {t["signal"] for t in document["step"]["command"][-2]["terms"]}
    name = case[0]
    expected = {
        "pid": {"e", "I", "D"},
        "pid_act": {"e", "I", "D", "act"},
        "cd_over1": {"CD", "Over1", "e", "act"},
        "pid_act_res": {"e", "I", "D", "act"},
        "every": {"e", "I", "D", "act", "CD", "Over1"},
    }[name]
    assert expected <= kinds
    if name in ("pid_act_res", "every"):
        now, prev = ("r", "p") if case[1] == "direct" else ("u", "v")
        taps = {f"{now}{k}" for k in range(5)}
        taps |= {f"r{k}p" for k in range(5)} if now == "r" else {f"v{k}" for k in range(5)}
        assert taps <= kinds
    if case[3]:  # at the rails: the error and the differences saturate
        assert {"e_new"} | ({"CD", "D"} & kinds) <= saturated, saturated


def test_one_rule_changed_in_the_section_is_seen(bundles):
    """The comparison has teeth: the section with one rule changed (a product's rounding,
    the order of two updates, the fill-up gate, the rounding rule) no longer reproduces the
    trace."""
    document, trace = read_bundle(bundles[("every", "coupled", 18, False, "half_up", 48)])

    def product_shift(step):
        term = next(t for t in step["command"][-2]["terms"] if t["shift"] > 0)
        term["shift"] += 1

    def update_order(step):
        ops = step["observe"]
        at = next(i for i, op in enumerate(ops) if op["op"] == "copy" and op["target"] == "u0")
        ops[at - 1], ops[at] = ops[at], ops[at - 1]  # u0 stored before v0_new is computed

    def fill_gate(step):
        step["observe"][0]["fill_bins"] -= 1

    def rounding(step):
        step["rounding"]["rule"] = "truncate"

    for change in (product_shift, update_order, fill_gate, rounding):
        changed = copy.deepcopy(document)
        change(changed["step"])
        assert first_difference(reproduce(changed, trace), trace) is not None, change.__name__


def test_the_interpreter_uses_nothing_of_the_project():
    """Its module's names are the standard library's, pytest's and its own (the project is
    imported only inside the fixture that writes the bundles)."""
    import types

    of_project = [
        name
        for name, value in globals().items()
        if (isinstance(value, types.ModuleType) and value.__name__.startswith("mu2e_ablate"))
        or str(getattr(value, "__module__", "")).startswith("mu2e_ablate")
    ]
    assert of_project == []
