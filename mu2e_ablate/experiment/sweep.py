"""Sweeps: expand a multirun's overrides, validate every run before launching, watch the
records while Hydra's launcher runs the jobs, and report at the end.

Hydra does the launching (joblib on the local cores by default, submitit for SLURM); this
module only knows runs by their records, so progress and the final report are the same
whichever launcher ran them, and a rerun trains only what has no ``done`` record.
"""

from __future__ import annotations

import itertools
import os
import shutil
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import yaml
from hydra.core.override_parser.overrides_parser import OverridesParser

from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.paths import conf_dirs, register_user_conf, sweep_files, sweeps_dirs
from mu2e_ablate.config.schema import ConfigError, EvalConfig, RunConfig
from mu2e_ablate.experiment.records import (
    CEILING_ROW,
    check_results_dir,
    record_state,
    run_id,
    stale_note,
)
from mu2e_ablate.experiment.requests import PAPER_TABLE, TableRequest, table_request
from mu2e_ablate.util.atomic import clean_stale_temps
from mu2e_ablate.util.progress import progress_bar
from mu2e_ablate.util.redact import redact

DEFAULT_SEEDS = EvalConfig().setting_seeds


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
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from mu2e_ablate.config.paths import CONF_DIR

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", overrides=[*overrides, *hydra_args], return_hydra_config=True)
    except Exception as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(
            f"{' '.join(hydra_args)} is invalid ({first}): accepted hydra/launcher=joblib, submitit_local, "
            "submitit_slurm (ray with the [ray] extra) and the hydra.launcher.* settings of that launcher"
        ) from None
    finally:
        GlobalHydra.instance().clear()
    n_jobs = cfg.hydra.launcher.get("n_jobs") if "launcher" in cfg.hydra else None
    if n_jobs is not None and not (isinstance(n_jobs, int) and (n_jobs >= 1 or n_jobs == -1)):
        raise ConfigError(
            f"hydra.launcher.n_jobs={n_jobs!r} is invalid: accepted an integer >= 1, or -1 (all cores)"
        )


SWEEP_KEYS = ("description", "experiments", "overrides", "seeds", "reference", "paper_rows")
"""Keys of a sweep file: ``experiments`` (list), ``overrides`` (list of sweep overrides),
``seeds`` (list), ``reference`` (the label of the row the others are tested against),
``paper_rows`` (how many of the first rows are the paper's table)."""


def named_sweep(name: str) -> dict:
    """Read and check ``sweeps/<name>.yaml`` (or a path to a .yaml file); see ``SWEEP_KEYS``.
    A name is looked up in the user's sweeps dir first (``./sweeps`` or ``$MU2E_SWEEPS_DIR``),
    then in the package's (``config.paths.sweep_files``)."""
    conf_dirs()  # a bad MU2E_CONF_DIR: its one line before the sweep's runs are composed
    register_user_conf()  # its plan composes the runs (check_hydra_overrides among them)
    found = sweep_files()
    path = Path(name) if name.endswith(".yaml") else found.get(name)
    if path is None or not path.is_file():
        dirs = ", ".join(str(d) for d in sweeps_dirs())
        raise ConfigError(
            f"sweep {name!r} is unknown: accepted {list(found)} (the .yaml files of {dirs}) "
            "or a path to a .yaml file"
        )
    spec = yaml.safe_load(path.read_text()) or {}
    unknown = set(spec) - set(SWEEP_KEYS)
    if unknown:
        raise ConfigError(
            f"sweep file {path} has unknown keys {sorted(unknown)}: accepted {', '.join(SWEEP_KEYS)}"
        )
    return spec


def sweep_args(spec: dict, extra: Sequence[str]) -> list[str]:
    """Multirun arguments of a named sweep; ``extra`` overrides (``seed=0,1`` among them) win."""
    args = [f"experiment={','.join(spec['experiments'])}"] if spec.get("experiments") else []
    args += [str(o) for o in spec.get("overrides", [])]
    extra = list(extra)
    if not any(a.startswith("seed=") for a in extra):
        args.append("seed=" + ",".join(str(s) for s in spec.get("seeds", DEFAULT_SEEDS)))
    return args + extra


@dataclass
class SweepStatus:
    done: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)


def status_of(plan: SweepPlan, warn: bool = False) -> SweepStatus:
    """Where each distinct run of the plan stands, from its record: a corrupt record, or a
    stale one (made by other code, see ``record_state``), counts as missing."""
    status = SweepStatus()
    for rid, run in distinct_runs(plan).items():
        state, _ = record_state(run, warn)
        if state == "done":
            status.done.append(rid)
        elif state == "failed":
            status.failed.append(rid)
        else:
            status.missing.append(rid)
    return status


def distinct_runs(plan: SweepPlan) -> dict[str, RunConfig]:
    """The plan's runs by run id, in plan order (``SweepPlan.distinct``)."""
    return plan.distinct


def stale_lines(request: TableRequest, plan: SweepPlan) -> list[str]:
    """One line per row whose done records were made by other code: they train again."""
    runs = distinct_runs(plan)
    lines = []
    for row in request.rows:
        stale = [rec for rid in row.run_ids if (rec := _stale(runs[rid])) is not None]
        if stale:
            lines.append(
                f"sweep: row {row.label}: {len(stale)} of {len(row.run_ids)} runs train again, "
                f"their records were {stale_note(stale[0])}"
            )
    return lines


def _stale(run: RunConfig) -> dict | None:
    state, record = record_state(run)
    return record if state == "stale" else None


class SweepMonitor:
    """Progress of a sweep (done / skipped / failed / remaining) read from the records."""

    def __init__(self, plan: SweepPlan, interval_s: float = 2.0, enabled: bool = True) -> None:
        self.plan = plan
        self.interval_s = interval_s
        self.enabled = enabled
        self.skipped = set(status_of(plan).done)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def __enter__(self) -> SweepMonitor:
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self.enabled:
            self._thread.join()

    def _watch(self) -> None:
        total = len(self.plan.runs)
        with progress_bar(total, "sweep") as bar:
            while True:
                status = status_of(self.plan)
                finished = len(status.done) + len(status.failed)
                bar.set(
                    finished,
                    done=len(status.done) - len(self.skipped),
                    skipped=len(self.skipped),
                    failed=len(status.failed),
                    remaining=total - finished,
                )
                if self._stop.wait(self.interval_s):
                    break


def ensure_pid_gains(plan: SweepPlan) -> None:
    """Tune the PID and the PID+R once per tuning key before the jobs start, not once per
    parallel job; runs that are done need neither."""
    from mu2e_ablate.controllers.gains import gains_path, pidr_path, tuned_gains, tuned_pidr

    seen: set[Path] = set()
    for run in distinct_runs(plan).values():
        if record_state(run)[0] == "done":
            continue
        path = gains_path(run)
        if path not in seen:
            seen.add(path)
            tuned_gains(run)
        path = pidr_path(run)
        if path not in seen:
            seen.add(path)
            tuned_pidr(run)


@dataclass
class SweepOutcome:
    """Exit code of a sweep and its runs' status before and after (None if it never started)."""

    code: int
    plan: SweepPlan | None = None
    request: TableRequest | None = None
    done_before: int = 0
    done_after: int = 0


def trained_by(plan: SweepPlan, sweep_id: str) -> set[str]:
    """Run ids of the plan whose done record this sweep's jobs wrote (``provenance.sweep``)."""
    out = set()
    for rid, run in distinct_runs(plan).items():
        state, record = record_state(run)
        if state == "done" and record and record.get("provenance", {}).get("sweep") == sweep_id:
            out.add(rid)
    return out


def run_sweep(
    args: Sequence[str], name: str = "multirun", reference: str | None = None, paper_rows: int = 0
) -> SweepOutcome:
    """Validate every run of the sweep, launch it through Hydra, report; code 1 if any run
    failed or is missing at the end."""
    from mu2e_ablate.experiment.app import launch
    from mu2e_ablate.experiment.run import SWEEP_ENV

    sweep = with_default_seeds(args)
    plan = plan_sweep(sweep)
    request = table_request(plan.overrides, plan.runs, name, reference, paper_rows)
    for results_dir in {r.results_dir for r in plan.runs}:
        check_results_dir(Path(results_dir))
        if Path(results_dir).is_dir():  # what killed writers left: temp files, pending tables
            clean_stale_temps(Path(results_dir))
    ensure_pid_gains(plan)
    before = status_of(plan, warn=True)  # an unreadable record is named once, here
    total = len(distinct_runs(plan))
    print(f"sweep: {total} runs, {len(before.done)} already done", flush=True)
    for line in stale_lines(request, plan):
        print(line, flush=True)
    # BPTT runs first (the sweep's own and the RL runs' ceilings), so every RL job finds its
    # ceiling done and no two jobs train one ceiling. Hydra's multirun bookkeeping goes to
    # hydra.sweep.dir = <results_dir>/multirun (config.yaml), unless the arguments hold a
    # secret (a storage URL's password): then to a private temporary folder, removed after.
    hydra_args = [a for a in sweep if a.startswith("hydra")]
    private = tempfile.mkdtemp(prefix="mu2e-sweep-") if any(redact(a) != a for a in sweep) else None
    private_args = [f"hydra.sweep.dir={private}"] if private else []
    sweep_id = uuid.uuid4().hex
    os.environ[SWEEP_ENV] = sweep_id  # the jobs inherit it, whichever launcher starts them
    try:
        with SweepMonitor(plan):
            for group in ceiling_launches(plan):
                for part in composable_launches([*group, *hydra_args]):
                    launch([*part, *private_args], multirun=True)
            for part in composable_launches(sweep):
                launch([*part, *private_args], multirun=True)
    finally:
        os.environ.pop(SWEEP_ENV, None)
        if private is not None:
            shutil.rmtree(private, ignore_errors=True)
    after = status_of(plan)
    trained = len(trained_by(plan, sweep_id))
    elsewhere = len(after.done) - trained - len(before.done)
    by_others = f", {elsewhere} by another process" if elsewhere > 0 else ""
    print(
        f"sweep: {len(after.done)} done ({trained} trained, {len(before.done)} skipped{by_others}), "
        f"{len(after.failed)} failed, {len(after.missing)} missing",
        flush=True,
    )
    code = 0
    if after.failed or after.missing:
        names = ", ".join(after.failed + after.missing)
        print(
            f"mu2e-ablate: error: runs not done: {names} (rerun the same command to retry them)",
            file=sys.stderr,
        )
        code = 1
    return SweepOutcome(code, plan, request, len(before.done), len(after.done))


def ceiling_launches(plan: SweepPlan) -> list[list[str]]:
    """Multirun arguments that train the plan's BPTT runs and the ceilings of its RL runs
    that are not done yet, one launch per config (its seeds together)."""
    from mu2e_ablate.config.schema import BpttConfig
    from mu2e_ablate.experiment.records import CEILING_ROW, done_record
    from mu2e_ablate.experiment.run import ceiling_config

    planned = {run_id(r) for r in plan.runs}
    wanted: dict[str, tuple[list[str], RunConfig]] = {}  # run_id -> (overrides, config), plan order
    for overrides, run in zip(plan.overrides, plan.runs):
        if isinstance(run.algo, BpttConfig):
            wanted.setdefault(run_id(run), (overrides, run))
    for overrides, run in zip(plan.overrides, plan.runs):
        if isinstance(run.algo, BpttConfig):
            continue
        ceiling = ceiling_config(run)
        rid = run_id(ceiling)
        if rid in planned or rid in wanted:
            continue
        # The ceiling takes conf/algo/bptt.yaml as it is: the RL run's algo.* settings are
        # not BPTT's (and most are not even keys of its schema).
        rest = [o for o in overrides if not o.startswith(("algo=", "algo.", "row="))]
        launched = [*rest, "algo=bptt", f"row={CEILING_ROW}"]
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


def train_seconds_by_row(plan: SweepPlan, request: TableRequest) -> dict[str, float]:
    """Training wall time of the request's done runs, summed per row label, and of the
    ceilings that are no row of it, under ``ceiling`` [s]: where a table's time goes."""
    from mu2e_ablate.config.schema import BpttConfig
    from mu2e_ablate.experiment.records import done_record
    from mu2e_ablate.experiment.run import ceiling_config

    runs = distinct_runs(plan)
    out: dict[str, float] = {}
    for row in request.rows:
        records = [done_record(runs[rid]) for rid in row.run_ids]
        out[row.label] = sum(float(r["train_seconds"]) for r in records if r is not None)
    ceilings: dict[str, RunConfig] = {}
    for run in runs.values():
        if not isinstance(run.algo, BpttConfig):
            ceiling = ceiling_config(run)
            ceilings.setdefault(run_id(ceiling), ceiling)
    extra = [done_record(c) for rid, c in ceilings.items() if rid not in runs]
    if any(r is not None for r in extra):
        out[CEILING_ROW] = sum(float(r["train_seconds"]) for r in extra if r is not None)
    return out


def sweep_request_args(name: str, extra: Sequence[str]) -> tuple[list[str], str | None, int]:
    """A named sweep's multirun arguments, reference row and paper-row count."""
    spec = named_sweep(name)
    return sweep_args(spec, extra), spec.get("reference"), int(spec.get("paper_rows", 0))


def requested_table(args: Sequence[str]) -> tuple[TableRequest, str]:
    """The table that ``table``/``figures`` arguments ask for, and its results dir:
    ``[NAME] [overrides]`` (a named sweep, ``paper_table`` when no name is given) or
    ``-m overrides`` (the rows of that multirun)."""
    request, plan = requested_plan(args)
    return request, plan.runs[0].results_dir


def requested_plan(args: Sequence[str]) -> tuple[TableRequest, SweepPlan]:
    """The table ``args`` ask for (as ``requested_table``) and the plan of its runs."""
    args = list(args)
    if any(a in ("-m", "--multirun") for a in args):
        sweep = with_default_seeds([a for a in args if a not in ("-m", "--multirun")])
        name, reference, paper_rows = "multirun", None, 0
    else:
        name = (
            args.pop(0)
            if args and "=" not in args[0] and not args[0].startswith("-")
            else PAPER_TABLE
        )
        sweep, reference, paper_rows = sweep_request_args(name, args)
        name = Path(name).stem
    plan = plan_sweep(with_default_seeds(sweep))
    return table_request(plan.overrides, plan.runs, name, reference, paper_rows), plan


def named_sweep_command(name: str, extra: Sequence[str]) -> int:
    """``sweep NAME [overrides]``: run what is missing of ``sweeps/NAME.yaml``, then table and figures."""
    from mu2e_ablate.report.figures import write_figures
    from mu2e_ablate.report.table import write_tables
    from mu2e_ablate.studies.bench import write_bench

    args, reference, paper_rows = sweep_request_args(name, extra)
    start = time.perf_counter()
    outcome = run_sweep(args, Path(name).stem, reference, paper_rows)
    assert outcome.plan is not None and outcome.request is not None
    plan, request = outcome.plan, outcome.request
    results_dir = Path(plan.runs[0].results_dir)
    train_by_row = train_seconds_by_row(plan, request)
    figures = {
        "wall_s": time.perf_counter() - start,
        "runs": len(distinct_runs(plan)),
        "done_before": outcome.done_before,
        "done_after": outcome.done_after,
        "train_s_by_row": train_by_row,
        "args": plan.args,
    }
    if train_by_row:
        print(
            "sweep: training time by row [s, summed over seeds]: "
            + ", ".join(f"{row} {sec:.0f}" for row, sec in train_by_row.items()),
            flush=True,
        )
    section = f"sweep_{Path(name).stem}"
    write_bench(results_dir / "bench" / "bench.json", section, figures)
    if outcome.done_before == 0:
        write_bench(results_dir / "bench" / "bench.json", f"{section}_from_empty", figures)
    write_tables(results_dir, request)
    write_figures(results_dir, request)
    return outcome.code


__all__ = [
    "SweepOutcome",
    "merge_experiments",
    "named_sweep_command",
    "requested_plan",
    "requested_table",
    "run_sweep",
    "SweepMonitor",
    "SweepPlan",
    "ensure_pid_gains",
    "named_sweep",
    "plan_sweep",
    "status_of",
    "sweep_args",
    "with_default_seeds",
]
