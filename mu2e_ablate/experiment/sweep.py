"""Sweeps: expand a multirun's overrides, validate every run before launching, watch the
records while Hydra's launcher runs the jobs, and report at the end.

Hydra does the launching (joblib on the local cores by default, submitit for SLURM); this
module only knows runs by their records, so progress and the final report are the same
whichever launcher ran them, and a rerun trains only what has no ``done`` record.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from hydra.core.override_parser.overrides_parser import OverridesParser
from tqdm.auto import tqdm

from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.schema import ConfigError, EvalConfig, RunConfig
from mu2e_ablate.config.paths import SWEEPS_DIR
from mu2e_ablate.experiment.records import RECORD, read_record, run_dir, run_id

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
            axes.append([f"{key}={v}" for v in override.sweep_string_iterator()])
        else:
            axes.append([override.input_line])
    overrides = [list(combo) for combo in itertools.product(*axes)]
    runs = [compose_run(o)[1] for o in overrides]
    return SweepPlan(overrides, runs, list(args))


def named_sweep(name: str) -> dict:
    """Read ``sweeps/<name>.yaml``: ``experiments`` (list), ``seeds`` (list), ``overrides`` (list)."""
    path = Path(name) if name.endswith(".yaml") else SWEEPS_DIR / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in SWEEPS_DIR.glob("*.yaml"))
        raise ConfigError(f"sweep {name!r} is unknown: accepted {known} or a path to a .yaml file")
    spec = yaml.safe_load(path.read_text()) or {}
    unknown = set(spec) - {"experiments", "seeds", "overrides", "description"}
    if unknown:
        raise ConfigError(f"sweep file {path} has unknown keys {sorted(unknown)}: accepted experiments, seeds, overrides, description")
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
    """Progress bar of a sweep (done / skipped / failed / remaining, ETA) from the records."""

    def __init__(self, plan: SweepPlan, interval_s: float = 2.0, enabled: bool = True) -> None:
        self.plan = plan
        self.interval_s = interval_s
        self.enabled = enabled
        self.skipped = set(status_of(plan).done)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self.started = time.time()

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
        bar = tqdm(total=total, initial=len(self.skipped), desc="sweep", unit="run", dynamic_ncols=True)
        while True:
            status = status_of(self.plan)
            finished = len(status.done) + len(status.failed)
            bar.n = finished
            bar.set_postfix(
                done=len(status.done) - len(self.skipped), skipped=len(self.skipped),
                failed=len(status.failed), remaining=total - finished, refresh=False,
            )
            bar.refresh()
            if self._stop.wait(self.interval_s):
                break
        bar.close()


def ensure_pid_gains(plan: SweepPlan) -> None:
    """Tune the PID once per simulator before the jobs start, not once per parallel job."""
    from mu2e_ablate.controllers.gains import gains_path, tuned_gains

    seen: set[Path] = set()
    for run in plan.runs:
        path = gains_path(run)
        if path not in seen:
            seen.add(path)
            tuned_gains(run)


__all__ = [
    "SweepMonitor",
    "SweepPlan",
    "ensure_pid_gains",
    "named_sweep",
    "plan_sweep",
    "status_of",
    "sweep_args",
    "with_default_seeds",
]
