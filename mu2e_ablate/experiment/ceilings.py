"""Ceilings: the BPTT run that bounds an RL run's actor, what it is, and when it is trained.

An RL run's ceiling is BPTT through the differentiable simulator on the same actor, state,
sim and seed (``ceiling_config``), with the run's own ``train.bptt_*`` budget; a BPTT run is
its own. A record keeps its ceiling's SDF and run id (``ceiling_run_id``). RL runs that
share an actor structure share a ceiling, and a ceiling is often a row of the table too
(``bptt_headline`` is the headline's); one that is not is labelled ``row=ceiling``
(``CEILING_ROW``), which its run id does not read.

A sweep trains its BPTT runs and the ceilings that two or more of its RL runs share first
(``ceiling_launches``), so those RL jobs find their ceiling done and no two jobs train one
ceiling. A ceiling only one RL run needs is trained by that run's job, before its own
training (``experiment.run.execute``, as for a run started on its own), and those jobs go
first in the rows' launch (``own_ceilings_first``): such a ceiling, the MLP's above all,
then overlaps the other jobs instead of ending the ceilings' launch alone on one core.
Once trained, a record's ceiling is read back by ``ceiling_record``.

Runs started apart into one results dir (several commands at once, two sweeps) plan nothing
together: those that share a ceiling meet at its run lock (``experiment.locks``). The first
trains it; the others wait for its lock (``MU2E_LOCK_WAIT_S`` at most) and then read its done
record, so each ceiling is trained once and every run finishes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ValueType

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.presets import load_option
from mu2e_ablate.config.schema import BpttConfig, PidPolicy, RunConfig
from mu2e_ablate.experiment.planning import SweepPlan
from mu2e_ablate.experiment.records import (
    RECORD,
    RecordError,
    done_record,
    read_record,
    record_file,
    run_id,
)

CEILING_ROW = "ceiling"
"""Row label of a BPTT run planned as another row's ceiling (not a table row of its own)."""


def ceiling_config(cfg: RunConfig) -> RunConfig:
    """The run's ceiling: BPTT (``conf/algo/bptt.yaml``, the run's own ``train.bptt_*``
    budget) on the same actor, state, sim and seed. A neuralized PID's ceiling starts from
    the better of the PID and zero (``algo.start``) whatever the run's ``policy.init``: the
    bound belongs to the actor's structure, so runs that differ only in their start share it."""
    policy = replace(cfg.policy, init="pid") if isinstance(cfg.policy, PidPolicy) else cfg.policy
    return replace(cfg, algo=load_option("algo", "bptt"), policy=policy, row=CEILING_ROW)


def ceiling_run_id(cfg: RunConfig, ceiling: dict[str, Any] | None) -> str:
    """The ``ceiling_run_id`` of the run's record: its ceiling's (``ceiling``: that run's
    done record), or its own when it has none (a BPTT run is its structure's ceiling)."""
    return run_id(cfg) if ceiling is None else ceiling["run_id"]


def ceiling_record(results_dir: str | Path, record: dict[str, Any]) -> dict[str, Any]:
    """The done record of a record's ceiling (``ceiling_run_id``; a BPTT run's is its own),
    with its model file.

    Raises:
        RecordError: the ceiling's record is missing, not done, or has no model.
    """
    ceiling_id = str(record.get("ceiling_run_id") or record["run_id"])
    path = Path(results_dir) / "runs" / ceiling_id / RECORD
    if not path.is_file():
        raise RecordError(
            f"run {record['run_id']}'s ceiling record {path} is missing: rerun its sweep"
        )
    ceiling = read_record(path)
    if ceiling["status"] != "done" or not record_file(results_dir, ceiling, "model.zip").is_file():
        raise RecordError(
            f"run {record['run_id']}'s ceiling {ceiling_id} has no done record with a model: "
            "rerun its sweep"
        )
    return ceiling


def own_ceilings(plan: SweepPlan) -> dict[str, int]:
    """The ceilings that exactly one RL run of the plan needs and that are no BPTT run of it:
    ceiling run id -> the index in the plan of the RL run whose job trains it."""
    planned = {run_id(r) for r in plan.runs}
    users: dict[str, dict[str, int]] = {}  # ceiling -> {RL run id: its first index}
    for i, run in enumerate(plan.runs):
        if not isinstance(run.algo, BpttConfig):
            users.setdefault(run_id(ceiling_config(run)), {}).setdefault(run_id(run), i)
    return {c: next(iter(u.values())) for c, u in users.items() if len(u) == 1 and c not in planned}


def ceiling_launches(plan: SweepPlan) -> list[list[str]]:
    """Multirun arguments that train the plan's BPTT runs and the ceilings its RL runs share
    (not ``own_ceilings``) that are not done yet, one launch per config (its seeds together)."""
    planned = {run_id(r) for r in plan.runs}
    own = own_ceilings(plan)
    wanted: dict[str, tuple[list[str], RunConfig]] = {}  # run_id -> (overrides, config), plan order
    for overrides, run in zip(plan.overrides, plan.runs):
        if isinstance(run.algo, BpttConfig):
            wanted.setdefault(run_id(run), (overrides, run))
    for overrides, run in zip(plan.overrides, plan.runs):
        if isinstance(run.algo, BpttConfig):
            continue
        ceiling = ceiling_config(run)
        rid = run_id(ceiling)
        if rid in planned or rid in wanted or rid in own:
            continue
        # The ceiling takes conf/algo/bptt.yaml as it is: the RL run's algo.* settings are
        # not BPTT's (and most are not even keys of its schema).
        rest = [o for o in overrides if not o.startswith(("algo=", "algo.", "row="))]
        launched = [*rest, "algo=bptt", f"row={CEILING_ROW}"]
        if isinstance(run.policy, PidPolicy) and run.policy.init != "pid":
            launched.append("policy.init=pid")
        if run_id(compose_run(launched)[1]) != rid:
            raise ConfigError(
                f"the ceiling of {' '.join(overrides)} cannot be expressed as overrides "
                f"({' '.join(launched)} is another run): set its bptt settings in conf/algo/bptt.yaml"
            )
        wanted[rid] = (launched, ceiling)
    groups: dict[tuple[str, ...], list[str]] = {}
    for overrides, cfg in wanted.values():
        if done_record(cfg) is not None:
            continue
        key = tuple(o for o in overrides if not o.startswith("seed="))
        groups.setdefault(key, []).extend(
            o.removeprefix("seed=") for o in overrides if o.startswith("seed=")
        )
    return merge_experiments([[*key, "seed=" + ",".join(seeds)] for key, seeds in groups.items()])


def own_ceilings_first(plan: SweepPlan, args: Sequence[str]) -> list[str]:
    """The rows' launch ``args`` with the experiments whose jobs train their own ceiling
    first (``experiment=a,b,c`` reordered, the given order kept within each part): Hydra
    starts a multirun's jobs in order, so the long jobs start while every worker is free.
    ``args`` as they are when they hold no single ``experiment=`` list or no such ceiling
    is left to train."""
    first = {
        o.removeprefix("experiment=")
        for i in own_ceilings(plan).values()
        if done_record(ceiling_config(plan.runs[i])) is None
        for o in plan.overrides[i]
        if o.startswith("experiment=")
    }
    if not first:
        return list(args)
    # Only a plain comma list (experiment=a,b,c) is reordered: choice(...), a range or a
    # glob keep Hydra's own order. Its values as the plan read them (quotes kept).
    parsed = OverridesParser.create().parse_overrides(
        [a for a in args if not a.startswith("hydra")]
    )
    swept = [
        o
        for o in parsed
        if o.key_or_group == "experiment" and o.value_type == ValueType.SIMPLE_CHOICE_SWEEP
    ]
    if len(swept) != 1 or swept[0].input_line not in args:
        return list(args)
    names = [str(v) for v in swept[0].sweep_string_iterator()]
    ordered = [n for n in names if n in first] + [n for n in names if n not in first]
    line = swept[0].input_line
    return [f"experiment={','.join(ordered)}" if a == line else a for a in args]


def merge_experiments(launches: list[list[str]]) -> list[list[str]]:
    """Join launches that differ only in their ``experiment=`` into one (``experiment=a,b``).

    Each launch ends with a tail where one worker waits for the last job and starts a pool
    of workers that import torch anew. A table's ceilings would be one launch per actor
    structure; joined, every core stays busy until the last ceiling. The product of the
    joined launch is exactly the union of the launches it replaces.
    """
    # launch with its experiment= as a placeholder -> the experiments (first-seen order);
    # a launch without exactly one experiment= is its own key and is kept as it is
    groups: dict[tuple[str, ...], list[str]] = {}
    for launch in launches:
        names = [o for o in launch if o.startswith("experiment=")]
        if len(names) != 1:
            groups.setdefault(tuple(launch), [])
            continue
        template = tuple("experiment=*" if o == names[0] else o for o in launch)
        groups.setdefault(template, []).append(names[0].removeprefix("experiment="))
    return [
        [f"experiment={','.join(names)}" if o == "experiment=*" else o for o in template]
        for template, names in groups.items()
    ]


def ceiling_only_runs(runs: dict[str, RunConfig]) -> dict[str, RunConfig]:
    """The ceilings of the RL runs among ``runs`` (by run id) that are no run of ``runs``
    themselves: what a sweep trains beyond its rows, by run id, first-seen order."""
    ceilings: dict[str, RunConfig] = {}
    for run in runs.values():
        if not isinstance(run.algo, BpttConfig):
            ceiling = ceiling_config(run)
            ceilings.setdefault(run_id(ceiling), ceiling)
    return {rid: c for rid, c in ceilings.items() if rid not in runs}


def ceiling_only_train_seconds(runs: dict[str, RunConfig]) -> float | None:
    """Training wall time of the done ``ceiling_only_runs(runs)``, summed [s]; None when
    none of them is done."""
    records = [done_record(c) for c in ceiling_only_runs(runs).values()]
    if not any(r is not None for r in records):
        return None
    return sum(float(r["train_seconds"]) for r in records if r is not None)
