"""The records a table request names: read once, by run id, with the code that made them.

A request's rows name their runs by id (``experiment.requests``); ``load_records`` reads
each one's record, and ``check_one_code`` refuses a set made by several versions of the
code unless ``reuse_records=true``. The table, the figures and the robustness scoring all
read records through here.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mu2e_ablate.agents.model_file import check_model_file
from mu2e_ablate.experiment.records import (
    RECORD,
    RecordError,
    inside_runs,
    read_record,
    record_file,
)
from mu2e_ablate.experiment.requests import TableRequest
from mu2e_ablate.util.provenance import code_fingerprint


@dataclass
class Records:
    """The records of a request's runs, by run id."""

    done: dict[str, dict[str, Any]]
    failed: dict[str, dict[str, Any]]
    corrupt: list[str]
    """One line per unreadable record (corrupt, or of another version): counted as missing."""

    def done_of(self, run_ids: Iterable[str]) -> list[dict[str, Any]]:
        """The done records of ``run_ids`` (a row's), in their order; missing ones left out."""
        return [self.done[rid] for rid in run_ids if rid in self.done]


def load_records(results_dir: str | Path, request: TableRequest) -> Records:
    """The records of every run the request names; an unreadable one is named in
    ``corrupt`` and its run counts as missing."""
    runs = Path(results_dir) / "runs"
    if not runs.is_dir():
        raise RecordError(f"no run records under {runs}: run a sweep first (make table)")
    done: dict[str, dict[str, Any]] = {}
    failed: dict[str, dict[str, Any]] = {}
    corrupt: list[str] = []
    for rid in dict.fromkeys(rid for row in request.rows for rid in row.run_ids):
        path = inside_runs(runs / rid) / RECORD
        if not path.is_file():
            continue
        try:
            record = read_record(path)
        except RecordError as err:
            corrupt.append(str(err))
            continue
        (done if record["status"] == "done" else failed)[rid] = record
    return Records(done, failed, corrupt)


def code_versions(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The code fingerprints of ``records``: per fingerprint, its commits and run count."""
    out: dict[str, dict[str, Any]] = {}
    for record in records:
        entry = out.setdefault(record["code_fingerprint"], {"commits": [], "runs": 0})
        commit = record.get("versions", {}).get("git_commit", "unknown")
        if commit not in entry["commits"]:
            entry["commits"].append(commit)
        entry["runs"] += 1
    return out


def check_one_code(request: TableRequest, records: list[dict[str, Any]]) -> None:
    """Refuse to aggregate records of several code versions unless ``reuse_records``.

    Raises:
        RecordError: naming each fingerprint with its commits and run count.
    """
    versions = code_versions(records)
    if len(versions) > 1 and not request.reuse_records:
        listed = "; ".join(
            f"{fp} ({v['runs']} runs, commit {', '.join(c[:12] for c in v['commits'])})"
            for fp, v in versions.items()
        )
        raise RecordError(
            f"the records of {request.name} were made by {len(versions)} versions of the code: "
            f"{listed}; rerun the sweep to retrain the stale ones (the current code is "
            f"{code_fingerprint()}), or accept the mix with reuse_records=true"
        )


def check_models(results_dir: str | Path, request: TableRequest) -> None:
    """Every done record of the request, and its ceiling's, has a ``model.zip`` that is a
    whole zip archive: checked before ``figures`` or ``robustness`` writes or scores
    anything, so a truncated file is one line naming it, not SB3's ``ValueError`` after
    some figures are written.

    A request whose records are all unreadable (a hand-edited ``record.json``: a key of the
    wrong type, a missing one) is refused here too, naming each file and key: nothing is
    left to draw or score, and ``no done records`` would not say why.

    Raises:
        ModelFileError: naming the record's model file and what is wrong with it.
        RecordError: the unreadable records of a request with no readable done one.
    """
    records = load_records(results_dir, request)
    if not records.done and records.corrupt:
        raise RecordError(
            f"no readable done run record of {request.name}: {' | '.join(records.corrupt)}"
        )
    done = [records.done[rid] for rid in records.done]
    ceilings = {str(r["ceiling_run_id"]) for r in done if r.get("ceiling_run_id")}
    runs = Path(results_dir) / "runs"
    for rid in sorted(ceilings - set(records.done)):
        path = runs / rid / RECORD
        if path.is_file():
            try:
                record = read_record(path)
            except RecordError:
                continue  # the command names an unreadable ceiling itself
            if record["status"] == "done":
                done.append(record)
    for record in done:
        path = record_file(results_dir, record, "model.zip")
        if path.is_file():
            check_model_file(path)
