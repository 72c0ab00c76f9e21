"""Sweeps: run a multirun (``run_sweep``) or a named sweep (``run_named_sweep``) from a
validated plan, ceilings first, watching the records while Hydra's launcher runs the jobs,
and report at the end.

Hydra does the launching (joblib on the local cores by default, submitit for SLURM); a
sweep only knows runs by their records, so a rerun trains only what has no ``done`` record.
The parts live in their own modules, imported from there: the plan (``planning``), the
sweep files (``named_sweeps``), the ceilings (``ceilings``) and the progress (``monitor``).
"""

from __future__ import annotations

import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mu2e_ablate.experiment.ceilings import (
    CEILING_ROW,
    ceiling_launches,
    ceiling_only_train_seconds,
    own_ceilings_first,
)
from mu2e_ablate.experiment.locks import lock_wait_s
from mu2e_ablate.experiment.monitor import SweepMonitor, stale_lines, status_of
from mu2e_ablate.experiment.named_sweeps import (
    sweep_request_args,
    sweep_table_request,
)
from mu2e_ablate.experiment.planning import (
    SweepPlan,
    composable_launches,
    distinct_runs,
    plan_sweep,
    with_default_seeds,
)
from mu2e_ablate.experiment.records import check_results_dir, record_state
from mu2e_ablate.experiment.requests import TableRequest
from mu2e_ablate.util.atomic import clean_stale_temps
from mu2e_ablate.util.bench_file import bench_path, write_bench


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

    sweep = with_default_seeds(args)
    plan = plan_sweep(sweep)
    lock_wait_s()  # a bad $MU2E_LOCK_WAIT_S: one line before any job, not a warning per job
    request = sweep_table_request(plan, name, reference, paper_rows)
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
    # BPTT runs first (the sweep's own and the ceilings RL runs share), so those RL jobs find
    # their ceiling done and no two jobs train one ceiling; then the rows, those that train
    # a ceiling of their own first (``own_ceilings_first``). Hydra's multirun bookkeeping goes to
    # hydra.sweep.dir = <results_dir>/multirun (multirun.yaml), inside the results dir; it
    # holds no storage password (``launch`` hands Hydra the arguments redacted).
    hydra_args = [a for a in sweep if a.startswith("hydra")]
    # Each job's config names this sweep (whichever launcher or reused worker runs it), so
    # its record says who trained it.
    sweep_id = uuid.uuid4().hex
    own = [f"sweep_id={sweep_id}"]
    with SweepMonitor(plan):
        for group in ceiling_launches(plan):
            for part in composable_launches([*group, *hydra_args]):
                launch([*part, *own], multirun=True, composed=True)
        for part in composable_launches(own_ceilings_first(plan, sweep)):
            launch([*part, *own], multirun=True, composed=True)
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


def train_seconds_by_row(plan: SweepPlan, request: TableRequest) -> dict[str, float]:
    """Training wall time of the request's done runs, summed per row label, and of the
    ceilings that are no row of it, under ``ceiling`` [s]: where a table's time goes."""
    from mu2e_ablate.experiment.records import done_record

    runs = distinct_runs(plan)
    out: dict[str, float] = {}
    for row in request.rows:
        records = [done_record(runs[rid]) for rid in row.run_ids]
        out[row.label] = sum(float(r["train_seconds"]) for r in records if r is not None)
    ceilings = ceiling_only_train_seconds(runs)
    if ceilings is not None:
        out[CEILING_ROW] = ceilings
    return out


def run_named_sweep(name: str, extra: Sequence[str]) -> SweepOutcome:
    """Run what is missing of ``sweeps/NAME.yaml`` (``extra`` overrides win) and write its
    wall time and training time by row to ``bench.json`` (section ``sweep_NAME``, and
    ``sweep_NAME_from_empty`` when nothing was done before)."""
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
    write_bench(bench_path(results_dir), section, figures)
    if outcome.done_before == 0:
        write_bench(bench_path(results_dir), f"{section}_from_empty", figures)
    return outcome


__all__ = [
    "SweepOutcome",
    "ensure_pid_gains",
    "run_named_sweep",
    "run_sweep",
    "train_seconds_by_row",
    "trained_by",
]
