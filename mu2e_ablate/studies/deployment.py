"""The exportable controllers of a done record, and their fixed-point builds.

Per record: its PID (the record's gains), PID+R (as tuned on its nominal simulator), its
agent and its ceiling's actor when they are linear over the features (a PPO, TRPO or ARS
neuralized PID, a BPTT actor, through SB3 or SBX; not SAC's tanh-squashed mean, not an MLP:
those leave as ONNX, ``studies.export``). A state word's
format follows the float step's peak on ``deploy.range_spills`` training spills of the
record's setting (never its held-out spills, on which the builds are scored).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mu2e_ablate.config.schema import DeployConfig, SimConfig
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.deploy.emulate import FloatStep, closed_loop
from mu2e_ablate.deploy.plan import FixedPlan, WordLengths, fixed_plan
from mu2e_ablate.deploy.program import Program, build_program
from mu2e_ablate.deploy.spec import ControllerSpec, linear_spec, pid_spec
from mu2e_ablate.experiment.records import record_file
from mu2e_ablate.studies.robustness import Subject
from mu2e_ablate.util.provenance import stable_hash

KINDS = ("agent", "ceiling", "pid", "pidr")
"""The controllers of a record, in the order of the export's directories."""


def record_specs(results_dir: str, subject: Subject, pidr: Any) -> dict[str, ControllerSpec]:
    """The exportable controllers of ``subject`` (kind -> spec); ``pidr`` its PID+R."""
    from mu2e_ablate.agents.policies import linear_parameters
    from mu2e_ablate.experiment.run import evaluation_sim
    from mu2e_ablate.studies.robustness import _policy
    from mu2e_ablate.task.features import resonator_bank

    sim = evaluation_sim(subject.run)
    common: dict[str, Any] = {
        "step_ms": sim.step_ms,
        "fill_bins": sim.fill_bins,
        "latency_steps": sim.latency_steps,
    }
    out: dict[str, ControllerSpec] = {}
    bank = resonator_bank(subject.run.state, subject.run.sim)
    for kind, record in (("agent", subject.record), ("ceiling", subject.ceiling)):
        path = record_file(results_dir, record, "model.zip")
        backend = str(record.get("backend", "sb3"))
        linear = linear_parameters(
            _policy(str(path), str(record["algo"]), str(record["created"]), backend)
        )
        if linear is not None:  # SB3's linear layer or SBX's Flax parameters, float32 exactly
            weights, bias = linear
            out[kind] = linear_spec(weights.tolist(), bias, record["features"], bank, **common)
    out["pid"] = pid_spec(PidGains(**subject.record["pid_gains"]), **common)
    out["pidr"] = linear_spec(
        pidr.weights.detach().double().tolist(),
        float(pidr.bias),
        pidr.feature_names,
        pidr.resonators,
        **common,
    )
    return {k: out[k] for k in KINDS if k in out}


def spec_key(spec: ControllerSpec) -> str:
    return stable_hash(spec.to_json(), 12)


def word_lengths(deploy: DeployConfig, bits: int | None = None) -> WordLengths:
    """The build of ``deploy`` (``bits``: the study's data and coefficient words, with the
    input and command keeping their integer bits and the accumulator max(acc_bits,
    min(2 bits + 8, 62)))."""
    in_int = deploy.data_bits - deploy.input_frac_bits
    out_int = deploy.data_bits - deploy.output_frac_bits
    if bits is None:
        data, coef, acc = deploy.data_bits, deploy.coef_bits, deploy.acc_bits
    else:
        data, coef = bits, bits
        acc = max(deploy.acc_bits, min(2 * bits + 8, 62))
    return WordLengths(
        data_bits=data,
        coef_bits=coef,
        acc_bits=acc,
        rounding=deploy.rounding,
        headroom_bits=deploy.headroom_bits,
        input_int_bits=in_int,
        output_int_bits=out_int,
    )


@dataclass
class Ranged:
    """A controller's program and the float step's peaks that size its state words."""

    program: Program
    peaks: dict[str, float]

    def plan(self, words: WordLengths) -> FixedPlan:
        return fixed_plan(self.program, self.peaks, words)


def ranged(
    spec: ControllerSpec, realisation: str, sim: SimConfig, seed: int, spills: int
) -> Ranged:
    """``spec``'s program with its peaks on ``spills`` training spills of setting ``seed``."""
    from mu2e_ablate.sim import Episode, draw_disturbance
    from mu2e_ablate.sim.seeding import Purpose

    program = build_program(spec, realisation)
    step = FloatStep(program)
    episodes = [Episode(seed, Purpose.TRAIN, i) for i in range(spills)]
    closed_loop(sim, draw_disturbance(sim, episodes), step)
    return Ranged(program, dict(step.peaks))
