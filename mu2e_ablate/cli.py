"""Command line: ``mu2e-ablate [SUBCOMMAND] [key=value ...]``.

Without a subcommand the arguments go to the Hydra app (one run, or ``-m`` for a
multirun). Subcommands take the same ``key=value`` overrides:

- ``tune-pid``: gradient-tune the PID gains and write the gains file,
- ``baseline``: noise vs tuned PID on setting seeds 0..8, table and spill figure,
- ``bench``: the performance benchmark, written to ``<results_dir>/bench/bench.json``,
- ``sweep NAME``: run what is missing of ``sweeps/NAME.yaml``, then ``table`` and ``figures``,
- ``table``: aggregate the run records into ``tables/ablation.{csv,tex}``,
- ``figures``: draw the figures of the run records into ``figures/``.

``-m key=a,b ...`` is a multirun: every combination, over setting seeds 0..8 unless
``seed=`` is given, each run skipped if its record is already done.

Overrides are validated before anything runs; a bad one prints one line naming the key
and what is accepted, exits with status 2, and writes nothing.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from mu2e_ablate.config.schema import ConfigError, RunConfig

if TYPE_CHECKING:
    from mu2e_ablate.experiment.sweep import SweepPlan

REPORT_SUBCOMMANDS = ("sweep", "table", "figures")


def _tune_pid(run: RunConfig) -> None:
    from mu2e_ablate.controllers.gains import gains_path, tune_and_write

    gains, meta = tune_and_write(run)
    print(
        f"PID gains K_P={gains.kp:.5g} K_I={gains.ki:.5g} K_D={gains.kd:.5g}: tuning-set SDF "
        f"{meta['tuning_sdf_start']:.4f} -> {meta['tuning_sdf']:.4f}; wrote {gains_path(run)}"
    )


def _baseline(run: RunConfig) -> None:
    from mu2e_ablate.report.baseline import write_baseline_report

    write_baseline_report(run)


def _bench(run: RunConfig) -> None:
    from mu2e_ablate.studies.bench import run_bench

    run_bench(run)


COMMANDS: dict[str, Callable[[RunConfig], None]] = {
    "tune-pid": _tune_pid,
    "baseline": _baseline,
    "bench": _bench,
}


def fail(message: str) -> int:
    print(f"mu2e-ablate: error: {message}", file=sys.stderr)
    return 2


@dataclass
class SweepOutcome:
    """Exit code of a sweep and its runs' status before and after (None if it never started)."""

    code: int
    plan: SweepPlan | None = None
    done_before: int = 0
    done_after: int = 0


def run_sweep(args: list[str]) -> SweepOutcome:
    """Validate every run of the sweep, launch it through Hydra, report; code 1 if any run failed."""
    from mu2e_ablate.experiment.sweep import (
        SweepMonitor,
        ensure_pid_gains,
        plan_sweep,
        status_of,
        with_default_seeds,
    )

    sweep = with_default_seeds([a for a in args if a not in ("-m", "--multirun")])
    try:
        plan = plan_sweep(sweep)
    except ConfigError as err:
        return SweepOutcome(fail(str(err)))
    ensure_pid_gains(plan)
    from mu2e_ablate.experiment.app import app

    before = status_of(plan)
    print(f"sweep: {len(plan.runs)} runs, {len(before.done)} already done", flush=True)
    # Hydra's multirun bookkeeping goes to hydra.sweep.dir = <results_dir>/multirun (config.yaml).
    with SweepMonitor(plan, enabled=sys.stderr.isatty() or "MU2E_PROGRESS" in os.environ):
        sys.argv = [sys.argv[0], "-m", *sweep]
        app()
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
        print(f"mu2e-ablate: error: runs not done: {names} (rerun the same command to retry them)", file=sys.stderr)
        code = 1
    return SweepOutcome(code, plan, len(before.done), len(after.done))


def named_sweep_command(args: list[str]) -> int:
    """``sweep NAME [overrides]``: run what is missing of ``sweeps/NAME.yaml``, then table and figures."""
    from mu2e_ablate.experiment.sweep import named_sweep, sweep_args

    if not args or "=" in args[0]:
        return fail("sweep needs a name: accepted a file name in sweeps/ (e.g. paper_table) or a .yaml path")
    try:
        spec = named_sweep(args[0])
    except ConfigError as err:
        return fail(str(err))
    start = time.perf_counter()
    outcome = run_sweep(sweep_args(spec, args[1:]))
    if outcome.plan is None:
        return outcome.code
    _record_sweep_wall(args[0], outcome, time.perf_counter() - start)
    report = report_command([a for a in args[1:] if a.startswith("results_dir=")])
    return outcome.code or report


def _record_sweep_wall(name: str, outcome: SweepOutcome, seconds: float) -> None:
    """Put the sweep's wall time into the results' bench.json (also as ``..._from_empty``
    when nothing was done before it)."""
    from mu2e_ablate.studies.bench import write_bench

    assert outcome.plan is not None
    plan = outcome.plan
    path = Path(plan.runs[0].results_dir) / "bench" / "bench.json"
    figures = {
        "wall_s": seconds, "runs": len(plan.runs), "done_before": outcome.done_before,
        "done_after": outcome.done_after, "args": plan.args, "target_wall_s_full_paper_table": 900,
    }
    write_bench(path, f"sweep_{Path(name).stem}", figures)
    if outcome.done_before == 0:
        write_bench(path, f"sweep_{Path(name).stem}_from_empty", figures)


def report_command(args: list[str], figures: bool = True, table: bool = True) -> int:
    """``table`` / ``figures``: aggregate the run records under results_dir."""
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.experiment.records import RecordError

    try:
        # Other overrides (as passed to a sweep) are validated but only results_dir matters.
        results_dir = compose_run([a for a in args if "," not in a])[1].results_dir
    except ConfigError as err:
        return fail(str(err))
    try:
        if table:
            from mu2e_ablate.report.table import write_tables

            write_tables(results_dir)
        if figures:
            from mu2e_ablate.report.figures import write_figures

            write_figures(results_dir)
    except (RecordError, FileNotFoundError) as err:
        return fail(str(err))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)
    from mu2e_ablate.config.compose import compose_run

    if args and args[0] == "sweep":
        return named_sweep_command(args[1:])
    if args and args[0] == "table":
        return report_command(args[1:], figures=False)
    if args and args[0] == "figures":
        return report_command(args[1:], table=False)
    if args and args[0] in COMMANDS:
        try:
            _, run = compose_run(args[1:])
        except ConfigError as err:
            return fail(str(err))
        COMMANDS[args[0]](run)
        return 0
    if args and not args[0].startswith("-") and "=" not in args[0]:
        accepted = ", ".join([*COMMANDS, *REPORT_SUBCOMMANDS])
        return fail(f"unknown subcommand {args[0]!r}: accepted {accepted} or key=value overrides")
    if any(a in ("-m", "--multirun") for a in args):
        return run_sweep(args).code
    if not any(a.startswith("-") for a in args):
        try:
            compose_run(args)
        except ConfigError as err:
            return fail(str(err))
    from mu2e_ablate.experiment.app import app

    sys.argv = [sys.argv[0], *args]
    app()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
