"""Where a sweep's runs stand, read from their records alone: done, failed or missing
(``status_of``), which rows train again because their records are stale (``stale_lines``),
and a progress thread that shows it while the launcher runs the jobs (``SweepMonitor``).

Reading only the records makes the progress and the final report the same whichever
launcher (joblib, submitit, Ray) ran the jobs.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.experiment.planning import SweepPlan, distinct_runs
from mu2e_ablate.experiment.records import record_state, stale_note
from mu2e_ablate.experiment.requests import TableRequest
from mu2e_ablate.util.progress import progress_bar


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
