"""The plan of a sweep: its multirun arguments expanded into runs, each composed and
validated before anything starts, and the same arguments cut into launches Hydra can start.

A plan is the product of the sweep's value lists (``a=1,2 b=x,y``): one list of overrides and
one typed config per run, in Hydra's order. Every run is composed here, so a bad override
costs one line before any tuning or training; Hydra's own ``hydra/...`` and ``hydra.*``
arguments are composed with the first run's (``check_hydra_overrides``).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

from hydra.core.override_parser.overrides_parser import OverridesParser

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run, hydra_compose
from mu2e_ablate.config.schema import EvalConfig, RunConfig
from mu2e_ablate.experiment.records import run_id

DEFAULT_SEEDS = EvalConfig().setting_seeds
"""The setting seeds of a sweep that names none (``seed=``)."""


@dataclass
class SweepPlan:
    """The runs of a sweep, each with its overrides and typed config."""

    overrides: list[list[str]]
    runs: list[RunConfig]
    args: list[str] = field(default_factory=list)
    """The multirun arguments handed to Hydra (sweep overrides plus hydra/ overrides)."""

    @cached_property
    def distinct(self) -> dict[str, RunConfig]:
        """The runs by run id, in plan order (two overrides can name one run); hashed once,
        not at every poll of the progress monitor."""
        out: dict[str, RunConfig] = {}
        for run in self.runs:
            out.setdefault(run_id(run), run)
        return out


def distinct_runs(plan: SweepPlan) -> dict[str, RunConfig]:
    """The plan's runs by run id, in plan order (``SweepPlan.distinct``)."""
    return plan.distinct


def with_default_seeds(args: Sequence[str]) -> list[str]:
    """A multirun fans out over setting seeds 0..8 unless ``seed=`` is given."""
    args = list(args)
    if not any(a.split("=")[0].lstrip("+~") == "seed" for a in args if "=" in a):
        args.append("seed=" + ",".join(str(s) for s in DEFAULT_SEEDS))
    return args


def plan_sweep(args: Sequence[str]) -> SweepPlan:
    """Expand sweep overrides (``a=1,2 b=x,y``) and compose and validate every run."""
    parser = OverridesParser.create()
    try:
        parsed = parser.parse_overrides(list(args))
    except Exception as err:  # hydra's OverrideParseException
        raise ConfigError(f"cannot parse overrides: {str(err).splitlines()[0]}") from None
    axes: list[list[str]] = []
    for override in parsed:
        if override.is_hydra_override():
            continue
        key = override.get_key_element()
        if override.is_sweep_override():
            try:
                values = list(override.sweep_string_iterator())
            except Exception:  # interval(a,b): a range only a sweeper like Optuna can sample
                raise ConfigError(
                    f"{override.input_line} cannot be swept by the basic sweeper: accepted a comma "
                    "list (a=1,2,3), range(start,stop[,step]) or choice(...); use `mu2e-ablate optuna` to search a range"
                ) from None
            if key.lstrip("+~") == "results_dir":
                # one sweep, one results dir: its table and figures read and write there
                raise ConfigError(
                    f"{override.input_line} is invalid: a sweep over results dirs; accepted one "
                    "directory (quote a path that holds a comma: 'results_dir=\"A,B\"')"
                )
            repeated = sorted({v for v in values if values.count(v) > 1})
            if repeated:
                raise ConfigError(
                    f"{override.input_line} lists {', '.join(repeated)} more than once: "
                    "accepted distinct values (each run once)"
                )
            axes.append([f"{key}={v}" for v in values])
        else:
            axes.append([str(override.input_line)])
    overrides = [list(combo) for combo in itertools.product(*axes)]
    if not overrides or any(not axis for axis in axes):
        raise ConfigError(
            f"the sweep {' '.join(args)} has no runs: accepted non-empty value lists (e.g. seed=0,1)"
        )
    check_hydra_overrides(
        [str(o.input_line) for o in parsed if o.is_hydra_override()], overrides[0]
    )
    return SweepPlan(overrides, compose_runs(overrides), list(args))


def compose_runs(overrides: Sequence[Sequence[str]]) -> list[RunConfig]:
    """Compose each run's overrides; runs that differ only in ``seed=`` are composed once
    and take their seed by ``replace`` (which runs the schema's checks again): a Hydra
    compose costs a good part of a second, and a table has 9 seeds per row."""
    composed: dict[tuple[str, ...], RunConfig] = {}
    runs = []
    for over in overrides:
        seeds = [o for o in over if o.split("=", 1)[0] == "seed"]
        rest = tuple(o for o in over if o not in seeds)
        value = seeds[0].split("=", 1)[1] if len(seeds) == 1 else ""
        if not value.isdigit():  # no seed, or one to be refused: Hydra's own message
            runs.append(compose_run(list(over))[1])
            continue
        if rest not in composed:
            composed[rest] = compose_run([*rest, seeds[0]])[1]
        runs.append(replace(composed[rest], seed=int(value)))
    return runs


def check_hydra_overrides(hydra_args: Sequence[str], overrides: Sequence[str]) -> None:
    """Compose Hydra's own config with the ``hydra/...`` and ``hydra.*`` overrides before any
    work starts (an unknown launcher or a malformed launcher setting, one line); the joblib
    launcher's ``n_jobs`` must be a positive count or -1 (all cores)."""
    if not hydra_args:
        return
    try:  # registered there, so it does not matter whether a run was composed before
        cfg = hydra_compose([*overrides, *hydra_args], return_hydra_config=True)
    except Exception as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(
            f"{' '.join(hydra_args)} is invalid ({first}): accepted hydra/launcher=joblib, submitit_local, "
            "submitit_slurm (ray with the [ray] extra) and the hydra.launcher.* settings of that launcher"
        ) from None
    n_jobs = cfg.hydra.launcher.get("n_jobs") if "launcher" in cfg.hydra else None
    if n_jobs is not None and not (isinstance(n_jobs, int) and (n_jobs >= 1 or n_jobs == -1)):
        raise ConfigError(
            f"hydra.launcher.n_jobs={n_jobs!r} is invalid: accepted an integer >= 1, or -1 (all cores)"
        )


def composable_launches(args: Sequence[str]) -> list[list[str]]:
    """``args`` as Hydra multiruns that Hydra can start: one, or one per ``experiment=``
    value when the sweep's master config cannot be composed.

    Before its jobs, a Hydra multirun composes the config without the sweep's swept values:
    ``-m experiment=ars_headline,ars_resonator algo.keep_best=true`` composes
    ``algo.keep_best=true`` on the default ``algo=ppo``, whose schema has no such key, and
    fails though every job of it is valid (``plan_sweep`` composed each one).
    """
    parser = OverridesParser.create()
    parsed = parser.parse_overrides([a for a in args if not a.startswith("hydra")])
    master = [o.input_line for o in parsed if not o.is_sweep_override() and o.input_line]
    experiments = [o for o in parsed if o.key_or_group == "experiment" and o.is_sweep_override()]
    if not experiments:
        return [list(args)]
    try:
        compose_run(master)
    except ConfigError:
        values = list(experiments[0].sweep_string_iterator())
        line = experiments[0].input_line
        return [[f"experiment={v}" if a == line else a for a in args] for v in values]
    return [list(args)]
