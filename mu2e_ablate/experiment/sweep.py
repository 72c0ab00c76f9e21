"""Sweeps: expand a multirun's overrides, validate every run before launching, watch the
records while Hydra's launcher runs the jobs, and report at the end.

Hydra does the launching (joblib on the local cores by default, submitit for SLURM); this
module only knows runs by their records, so progress and the final report are the same
whichever launcher ran them, and a rerun trains only what has no ``done`` record.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from hydra.core.override_parser.overrides_parser import OverridesParser

from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.paths import SWEEPS_DIR
from mu2e_ablate.config.schema import ConfigError, EvalConfig, RunConfig
from mu2e_ablate.experiment.records import RECORD, check_results_dir, read_record, run_dir, run_id
from mu2e_ablate.util.progress import progress_bar

DEFAULT_SEEDS = EvalConfig().setting_seeds


@dataclass
class SweepPlan:
    """The runs of a sweep, each with its overrides and typed config."""

    overrides: list[list[str]]
    runs: list[RunConfig]
    args: list[str] = field(default_factory=list)
    """The multirun arguments handed to Hydra (sweep overrides plus hydra/ overrides)."""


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
    runs = [compose_run(o)[1] for o in overrides]
    return SweepPlan(overrides, runs, list(args))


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


def named_sweep(name: str) -> dict:
    """Read ``sweeps/<name>.yaml``: ``experiments`` (list), ``seeds`` (list), ``overrides`` (list)."""
    path = Path(name) if name.endswith(".yaml") else SWEEPS_DIR / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in SWEEPS_DIR.glob("*.yaml"))
        raise ConfigError(f"sweep {name!r} is unknown: accepted {known} or a path to a .yaml file")
    spec = yaml.safe_load(path.read_text()) or {}
    unknown = set(spec) - {"experiments", "seeds", "overrides", "description", "paper_rows"}
    if unknown:
        raise ConfigError(
            f"sweep file {path} has unknown keys {sorted(unknown)}: accepted experiments, seeds, overrides, description, paper_rows"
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


def status_of(plan: SweepPlan) -> SweepStatus:
    """Where each run of the plan stands, from its record (a corrupt record counts as missing)."""
    status = SweepStatus()
    for run in plan.runs:
        path = run_dir(run) / RECORD
        try:
            record = read_record(path) if path.is_file() else None
        except ValueError:
            record = None
        rid = run_id(run)
        if record is None:
            status.missing.append(rid)
        elif record["status"] == "done":
            status.done.append(rid)
        else:
            status.failed.append(rid)
    return status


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
    """Tune the PID and the PID+R once per simulator before the jobs start, not once per
    parallel job."""
    from mu2e_ablate.controllers.gains import gains_path, pidr_path, tuned_gains, tuned_pidr

    seen: set[Path] = set()
    for run in plan.runs:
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
    done_before: int = 0
    done_after: int = 0


def run_sweep(args: Sequence[str]) -> SweepOutcome:
    """Validate every run of the sweep, launch it through Hydra, report; code 1 if any run failed."""
    from mu2e_ablate.experiment.app import launch

    sweep = with_default_seeds(args)
    plan = plan_sweep(sweep)
    for results_dir in {r.results_dir for r in plan.runs}:
        check_results_dir(Path(results_dir))
    ensure_pid_gains(plan)
    before = status_of(plan)
    print(f"sweep: {len(plan.runs)} runs, {len(before.done)} already done", flush=True)
    # BPTT runs first (the sweep's own and the RL runs' ceilings), so every RL job finds its
    # ceiling done and no two jobs train one ceiling. Hydra's multirun bookkeeping goes to
    # hydra.sweep.dir = <results_dir>/multirun (config.yaml).
    hydra_args = [a for a in sweep if a.startswith("hydra")]
    with SweepMonitor(plan):
        for group in ceiling_launches(plan):
            launch([*group, *hydra_args], multirun=True)
        launch(sweep, multirun=True)
    after = status_of(plan)
    trained = len(set(after.done) - set(before.done))
    print(
        f"sweep: {len(after.done)} done ({trained} trained, {len(before.done)} skipped), "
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
    return SweepOutcome(code, plan, len(before.done), len(after.done))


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


def train_seconds_by_row(plan: SweepPlan) -> dict[str, float]:
    """Training wall time of the plan's done runs and their ceilings, summed per row label
    (ceilings under ``ceiling``) [s]: where a table's time goes."""
    from mu2e_ablate.config.schema import BpttConfig
    from mu2e_ablate.experiment.records import done_record
    from mu2e_ablate.experiment.run import ceiling_config

    runs = {run_id(r): r for r in plan.runs}
    for r in plan.runs:
        if not isinstance(r.algo, BpttConfig):
            ceiling = ceiling_config(r)
            runs.setdefault(run_id(ceiling), ceiling)
    out: dict[str, float] = {}
    for run in runs.values():
        record = done_record(run)
        if record is not None:
            out[record["row"]] = out.get(record["row"], 0.0) + float(record["train_seconds"])
    return out


def named_sweep_command(name: str, extra: Sequence[str]) -> int:
    """``sweep NAME [overrides]``: run what is missing of ``sweeps/NAME.yaml``, then table and figures."""
    from mu2e_ablate.report.figures import write_figures
    from mu2e_ablate.report.table import write_tables
    from mu2e_ablate.studies.bench import write_bench

    spec = named_sweep(name)
    start = time.perf_counter()
    outcome = run_sweep(sweep_args(spec, extra))
    assert outcome.plan is not None
    plan = outcome.plan
    results_dir = Path(plan.runs[0].results_dir)
    train_by_row = train_seconds_by_row(plan)
    figures = {
        "wall_s": time.perf_counter() - start,
        "runs": len(plan.runs),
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
    write_tables(results_dir)
    write_figures(results_dir)
    return outcome.code


__all__ = [
    "SweepOutcome",
    "merge_experiments",
    "named_sweep_command",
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
