"""The ablation table of a request (``experiment.requests``), from run records alone.

Each row of the request is its planned runs' done records, found by ``run_id``; a
planned seed without one is ``missing`` (or ``failed``), and nothing else of the results
dir enters the table. Rows come in the request's order, with its labels.

Per row and metric (``vs_pid``, ``vs_noise`` ... in %): the mean over seeds and its 95 %
bootstrap CI; ``p_vs_reference``: the paired t-test of the row's ``vs_pid`` against the
reference row's (the sweep file's ``reference:``) on the seeds both have, Holm-adjusted over
the rows, with the paired difference's CI, an exact sign-flip test and P(improve) beside it.
The statistics, and why each, are in ``report.stats``.

The table names the code it aggregates (``code_fingerprint`` and commit of its records)
and refuses records of several code versions unless ``reuse_records=true``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mu2e_ablate.experiment.record_sets import (
    Records,
    check_one_code,
    code_versions,
    load_records,
)
from mu2e_ablate.experiment.records import (
    COMPARISON_KEYS,
    SDF_KEYS,
    RecordError,
)
from mu2e_ablate.experiment.requests import RowRequest, TableRequest
from mu2e_ablate.report.latex import to_latex
from mu2e_ablate.report.markdown import to_markdown
from mu2e_ablate.report.stats import holm, iqm, mean_ci, paired_p, sign_flip_p
from mu2e_ablate.util.atomic import write_files_atomic
from mu2e_ablate.util.provenance import code_fingerprint, utc_now


def _metric(recs: list[dict[str, Any]], key: str) -> np.ndarray:
    """One value per record (NaN where a record has none, as ``headroom_captured`` may)."""
    return np.array([r[key] if r.get(key) is not None else math.nan for r in recs], dtype=float)


def _metrics(recs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and CI of every comparison, the IQM of vs_pid, and the mean SDFs of a row."""
    out: dict[str, Any] = {}
    for metric in COMPARISON_KEYS:
        values = _metric(recs, metric)
        mean, low, high = mean_ci(values[np.isfinite(values)])  # headroom_captured may be None
        out.update({f"{metric}_mean": mean, f"{metric}_ci_low": low, f"{metric}_ci_high": high})
    out["vs_pid_iqm"] = iqm(_metric(recs, "vs_pid"))
    for key in SDF_KEYS:
        out[f"{key}_mean"] = float(np.nanmean(_metric(recs, key))) if recs else math.nan
    return out


def _versus_reference(
    mine: dict[int, float], reference: dict[int, float], own: bool
) -> dict[str, float]:
    """The row's vs_pid against the reference row's, paired by seed."""
    shared = sorted(set(mine) & set(reference))
    diff = np.array([mine[s] - reference[s] for s in shared])
    if own or not diff.size:
        return {
            "p_vs_reference": math.nan,
            "diff_vs_reference_mean": math.nan,
            "diff_vs_reference_ci_low": math.nan,
            "diff_vs_reference_ci_high": math.nan,
            "p_signflip_vs_reference": math.nan,
            "p_improve_vs_reference": math.nan,
        }
    d_mean, d_low, d_high = mean_ci(diff)
    return {
        "p_vs_reference": paired_p(mine, reference),
        "diff_vs_reference_mean": d_mean,
        "diff_vs_reference_ci_low": d_low,
        "diff_vs_reference_ci_high": d_high,
        "p_signflip_vs_reference": sign_flip_p(diff),
        "p_improve_vs_reference": float(np.mean(diff > 0)),
    }


def _describe(row: RowRequest, recs: list[dict[str, Any]]) -> dict[str, Any]:
    """What a row is: its label, its axes (from its first record), its seed count."""
    first = recs[0] if recs else {}
    return {
        "row": row.label,
        "policy": first.get("policy"),
        "reward": first.get("reward"),
        "alpha": first.get("alpha"),
        "algo": first.get("algo"),
        "state": first.get("state"),
        "n_seeds": len(recs),
    }


def _seeds(row: RowRequest, recs: list[dict[str, Any]], records: Records) -> dict[str, str]:
    """Which of the row's planned seeds are done, missing (no record) or failed."""
    failed = [s for s, rid in zip(row.seeds, row.run_ids) if rid in records.failed]
    return {
        "seeds": " ".join(str(r["seed"]) for r in recs),
        "missing_seeds": " ".join(
            str(s)
            for s, rid in zip(row.seeds, row.run_ids)
            if rid not in records.done and rid not in records.failed
        ),
        "failed_seeds": " ".join(str(s) for s in failed),
    }


def _require_done(request: TableRequest, records: Records, present: list[dict[str, Any]]) -> None:
    """Refuse a table with no done record, saying what was found and what to run.

    Raises:
        RecordError: no row of the request has a done record.
    """
    if present:
        return
    unreadable = f"; unreadable: {' | '.join(records.corrupt)}" if records.corrupt else ""
    how = (
        "rerun the same -m command"
        if request.name == "multirun"
        else f"run the sweep first (mu2e-ablate sweep {request.name})"
    )
    raise RecordError(
        f"no done run records of {request.name} to aggregate ({len(records.failed)} failed"
        f"{unreadable}): {how}"
    )


def _vs_pid_by_seed(recs: list[dict[str, Any]]) -> dict[int, float]:
    """Each record's vs_pid by its seed: what the paired tests pair on."""
    return {r["seed"]: r["vs_pid"] for r in recs}


def _reference_vs_pid(
    request: TableRequest, by_row: list[tuple[RowRequest, list[dict[str, Any]]]]
) -> dict[int, float]:
    """The reference row's vs_pid by seed, what every row is tested against (empty: the
    request has no reference row, and no row is tested)."""
    if not request.reference:
        return {}
    return _vs_pid_by_seed(dict(by_row)[request.row(request.reference)])


def _line(
    position: int,
    row: RowRequest,
    recs: list[dict[str, Any]],
    records: Records,
    request: TableRequest,
    reference: dict[int, float],
) -> dict[str, Any]:
    """One line of the table: what the row is, its metrics with CIs, its test against the
    reference row, its seeds, and the run ids it aggregates. ``position``: its index in the
    request (the first ``paper_rows`` are the paper's)."""
    own = row.label == request.reference
    line = _describe(row, recs)
    line.update(_metrics(recs))
    line.update(_versus_reference(_vs_pid_by_seed(recs), reference, own))
    line.update(_seeds(row, recs, records))
    # A ceiling bounds its structure's agents: an agent above it (in the mean over
    # seeds) says the ceiling has not converged, and its capture above 100 % is marked.
    line["beats_ceiling"] = bool(line["vs_ceiling_mean"] > 0)
    line.update(
        {
            "timesteps": int(np.mean([r["timesteps"] for r in recs])) if recs else 0,
            "group_id": row.group_id,
            "reference": own,
            "beyond_paper": position >= request.paper_rows,
            "run_ids": " ".join(r["run_id"] for r in recs),
        }
    )
    return line


def _with_holm(frame: pd.DataFrame) -> pd.DataFrame:
    """Insert, after ``p_vs_reference``, its Holm adjustment over the table's rows and whether
    that is below 0.05 (``significant_vs_reference``; a row without a test is not)."""
    adjusted = holm(list(frame["p_vs_reference"]))
    frame.insert(frame.columns.get_loc("p_vs_reference") + 1, "p_vs_reference_holm", adjusted)
    frame.insert(
        frame.columns.get_loc("p_vs_reference_holm") + 1,
        "significant_vs_reference",
        [bool(p < 0.05) if math.isfinite(p) else False for p in adjusted],
    )
    return frame


def aggregate(records: Records, request: TableRequest) -> pd.DataFrame:
    """One line per row of the request, in its order (``_line``), with the Holm-adjusted
    tests against the reference row.

    Raises:
        RecordError: no row has a done record, or the records mix code versions.
    """
    by_row = [(row, records.done_of(row.run_ids)) for row in request.rows]
    present = [r for _, recs in by_row for r in recs]
    _require_done(request, records, present)
    check_one_code(request, present)
    reference = _reference_vs_pid(request, by_row)
    lines = [
        _line(i, row, recs, records, request, reference) for i, (row, recs) in enumerate(by_row)
    ]
    return _with_holm(pd.DataFrame(lines))


def table_provenance(request: TableRequest, records: Records) -> dict[str, Any]:
    """What a table was made of: the request, its reference row, the code versions of its
    records, the machines and simulator presets they were made on, whether a mix was
    accepted, and when."""
    present = list(records.done.values())
    return {
        "request": request.name,
        "reference": request.reference,
        "rows": [r.label for r in request.rows],
        "code": code_versions(present),
        "current_code": code_fingerprint(),
        "machines": sorted(
            {
                f"{r['provenance'].get('cpu', '?')}, {r['provenance'].get('cpus', '?')} cores"
                for r in present
                if isinstance(r.get("provenance"), dict)
            }
        ),
        # config.sim is a mapping in every done record (DONE_KEYS); a hand-edited one without
        # a name leaves it out of the title
        "simulators": sorted(
            {s for r in present if isinstance(s := r["config"]["sim"].get("name"), str)}
        ),
        "reuse_records": request.reuse_records,
        "created": utc_now(),
    }


SHOWN = (
    "row",
    "n_seeds",
    "vs_pid_mean",
    "vs_pid_ci_low",
    "vs_pid_ci_high",
    "vs_pidr_mean",
    "vs_ceiling_mean",
    "headroom_mean",
    "headroom_captured_mean",
    "vs_noise_mean",
    "sdf_agent_mean",
    "sdf_pid_mean",
    "p_vs_reference_holm",
)
"""The columns the table command prints (the CSV has them all)."""


def to_csv(frame: pd.DataFrame) -> str:
    """The table as CSV text that ``csv.reader`` reads back cell for cell, whatever a row
    label holds (a comma, a quote, a newline: the csv module quotes them, QUOTE_MINIMAL).

    A bare carriage return is the exception: Python's csv writer quotes only the characters
    of its line terminator (``\\n`` here) before 3.11.9 (CPython gh-67044), and a reader
    would split the row at it. A table with one has every text cell quoted
    (QUOTE_NONNUMERIC); every other table is written as it always was."""
    bare_cr = any(isinstance(v, str) and "\r" in v for c in frame.columns for v in frame[c])
    quoting = csv.QUOTE_NONNUMERIC if bare_cr else csv.QUOTE_MINIMAL
    return frame.to_csv(index=False, quoting=quoting, lineterminator="\n")


def write_tables(results_dir: str | Path, request: TableRequest) -> pd.DataFrame:
    """Write ``tables/<stem>.csv``, ``.tex``, ``.json`` (provenance) and ``.md`` (the page
    ``docs/results.md`` is) of the request, as one unit;
    print the table, its code versions and its gaps."""
    records = load_records(results_dir, request)
    frame = aggregate(records, request)
    provenance = table_provenance(request, records)
    out = Path(results_dir) / "tables"
    features = {r["group_id"]: list(r["features"]) for r in records.done.values()}
    # One unit: a kill never leaves a new CSV beside an old LaTeX table or provenance.
    write_files_atomic(
        {
            out / f"{request.stem}.csv": to_csv(frame),
            out / f"{request.stem}.tex": to_latex(frame, features),
            out / f"{request.stem}.json": json.dumps(provenance, indent=2) + "\n",
            out / f"{request.stem}.md": to_markdown(frame, provenance),
        }
    )
    print(frame[list(SHOWN)].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    for fp, entry in provenance["code"].items():
        current = " (the current code)" if fp == provenance["current_code"] else ""
        print(f"code {fp}{current}: {entry['runs']} runs, commit {', '.join(entry['commits'])}")
    if request.reuse_records and len(provenance["code"]) > 1:
        print("reuse_records=true: this table mixes records of several code versions")
    for _, r in frame.iterrows():
        if r["missing_seeds"]:
            print(f"missing: row {r['row']} seeds {r['missing_seeds']}")
    for line in records.corrupt:
        print(f"unreadable (counts as missing): {line}")
    for record in records.failed.values():
        print(
            f"failed: run {record['run_id']} seed {record.get('seed')}: {record.get('error', '?')}"
        )
    print(f"wrote {out / request.stem}.{{csv,tex,json,md}}")
    return frame
