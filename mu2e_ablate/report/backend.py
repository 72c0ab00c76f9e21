"""The backend table: each row of ``sweeps/backend.yaml`` (SBX) against its SB3 twin, the
same row of ``sweeps/backend_sb3.yaml`` (paper_table's runs), paired by setting seed.

Per row: each implementation's held-out SDF against the tuned PID (``vs_pid`` [%], mean and
95 % bootstrap CI over seeds), the paired difference SBX - SB3 with its CI, the paired t-test
(Holm-adjusted over the rows), the exact sign-flip test and P(SBX > SB3) (``report.table``'s
statistics: the reference of each row is its twin), whether the SBX mean lies inside the
twin's CI, and the training time per seed of each. Then each sweep's wall time from
``bench.json`` (``sweep_backend``, ``sweep_backend_sb3``).

``python -m mu2e_ablate.report.backend [RESULTS_DIR] [--doc docs/backend.md]`` writes
``<RESULTS_DIR>/tables/backend_twins.{csv,md}`` (beside the sweep's own ``backend.*``)
and, with ``--doc``, the table into the page between its ``<!-- backend-table -->`` markers.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mu2e_ablate.experiment.named_sweeps import requested_table
from mu2e_ablate.experiment.record_sets import load_records
from mu2e_ablate.report.markdown import ci_text, md_text
from mu2e_ablate.report.stats import holm, mean_ci
from mu2e_ablate.report.table import _versus_reference, _vs_pid_by_seed, to_csv
from mu2e_ablate.util.atomic import write_files_atomic, write_text_atomic

SWEEPS = {"sbx": "backend", "sb3": "backend_sb3"}
"""The sweep of each backend: the rows, and their twins in the same order."""
STEM = "backend_twins"
"""``tables/<STEM>.{csv,md}``: beside the backend sweep's own table (``tables/backend.*``)."""
BEGIN, END = "<!-- backend-table -->", "<!-- /backend-table -->"
"""The markers of the generated block in the docs page."""


def _rows(results_dir: str) -> list[tuple[str, list[dict[str, Any]], list[dict[str, Any]]]]:
    """(label, SBX records, SB3 records) of each row, in the sweep's order."""
    found = {}
    for backend, sweep in SWEEPS.items():
        request, _ = requested_table([sweep, f"results_dir={results_dir}"])
        records = load_records(results_dir, request)
        found[backend] = [(row.label, records.done_of(row.run_ids)) for row in request.rows]
    pairs = []
    for (label, sbx), (twin, sb3) in zip(found["sbx"], found["sb3"], strict=True):
        if label != twin:
            raise ValueError(f"the backend sweeps' rows differ: {label} against {twin}")
        pairs.append((label, sbx, sb3))
    return pairs


def backend_table(results_dir: str) -> pd.DataFrame:
    """One line per row: both implementations' vs_pid, their paired difference, its tests."""
    lines = []
    for label, sbx, sb3 in _rows(results_dir):
        mine, twin = _vs_pid_by_seed(sbx), _vs_pid_by_seed(sb3)
        line: dict[str, Any] = {"row": label, "n_pairs": len(set(mine) & set(twin))}
        for name, recs in (("sb3", sb3), ("sbx", sbx)):
            values = np.array([r["vs_pid"] for r in recs], dtype=float)
            mean, low, high = mean_ci(values) if values.size else (math.nan,) * 3
            line.update({f"{name}_vs_pid_mean": mean, f"{name}_vs_pid_ci_low": low})
            line.update({f"{name}_vs_pid_ci_high": high, f"{name}_seeds": len(recs)})
            seconds = [float(r["train_seconds"]) for r in recs]
            line[f"{name}_train_s_per_seed"] = float(np.mean(seconds)) if seconds else math.nan
        versus = _versus_reference(mine, twin, own=False)
        line.update({k.replace("vs_reference", "sbx_vs_sb3"): v for k, v in versus.items()})
        line["sbx_inside_sb3_ci"] = bool(
            line["sb3_vs_pid_ci_low"] <= line["sbx_vs_pid_mean"] <= line["sb3_vs_pid_ci_high"]
        )
        lines.append(line)
    frame = pd.DataFrame(lines)
    frame.insert(
        frame.columns.get_loc("p_sbx_vs_sb3") + 1,
        "p_sbx_vs_sb3_holm",
        holm(list(frame["p_sbx_vs_sb3"])),
    )
    return frame


def sweep_times(results_dir: str) -> dict[str, dict[str, Any]]:
    """Each backend sweep's wall time and training time by row, as ``sweep`` wrote them."""
    path = Path(results_dir) / "bench" / "bench.json"
    data = json.loads(path.read_text()) if path.is_file() else {}
    return {backend: data.get(f"sweep_{sweep}", {}) for backend, sweep in SWEEPS.items()}


def _number(value: float, digits: int) -> str:
    """A figure of the table, ``–`` where a row has none (no seeds of one backend yet)."""
    return "–" if not math.isfinite(value) else f"{value:.{digits}f}"


def to_markdown(frame: pd.DataFrame, times: dict[str, dict[str, Any]]) -> str:
    """The table and the sweeps' times, as the docs page shows them."""
    out = [
        "| row | seeds | SB3 vs PID [%] | SBX vs PID [%] | SBX - SB3, paired [points] | p (Holm) "
        "| sign-flip p | P(SBX > SB3) | SBX in SB3's CI | train s/seed SB3 | SBX |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in frame.iterrows():
        out.append(
            f"| {md_text(r['row'])} | {r['n_pairs']} "
            f"| {ci_text(r['sb3_vs_pid_mean'], r['sb3_vs_pid_ci_low'], r['sb3_vs_pid_ci_high'])} "
            f"| {ci_text(r['sbx_vs_pid_mean'], r['sbx_vs_pid_ci_low'], r['sbx_vs_pid_ci_high'])} "
            f"| {ci_text(r['diff_sbx_vs_sb3_mean'], r['diff_sbx_vs_sb3_ci_low'], r['diff_sbx_vs_sb3_ci_high'])} "
            f"| {_number(r['p_sbx_vs_sb3_holm'], 3)} | {_number(r['p_signflip_sbx_vs_sb3'], 3)} "
            f"| {_number(r['p_improve_sbx_vs_sb3'], 2)} "
            f"| {('yes' if r['sbx_inside_sb3_ci'] else 'no') if r['sbx_seeds'] else '–'} "
            f"| {_number(r['sb3_train_s_per_seed'], 1)} | {_number(r['sbx_train_s_per_seed'], 1)} |"
        )
    walls = {b: t.get("wall_s") for b, t in times.items()}
    if all(isinstance(w, int | float) for w in walls.values()):
        sb3, sbx = float(walls["sb3"]), float(walls["sbx"])  # type: ignore[arg-type]
        out += [
            "",
            f"Sweep wall time (`sweep_backend_sb3`, `sweep_backend` in bench.json): SB3 {sb3:.0f} s, "
            f"SBX {sbx:.0f} s, SBX / SB3 = {sbx / sb3:.2f}.",
        ]
    return "\n".join(out) + "\n"


def write_backend_table(results_dir: str, doc: Path | None = None) -> pd.DataFrame:
    """Write ``tables/backend_twins.{csv,md}`` (and the block of ``doc``) from the records alone."""
    frame = backend_table(results_dir)
    markdown = to_markdown(frame, sweep_times(results_dir))
    out = Path(results_dir) / "tables"
    page = None
    if doc is not None:  # checked before anything is written
        block = re.compile(re.escape(BEGIN) + ".*?" + re.escape(END), re.S)
        if not block.search(doc.read_text()):
            raise ValueError(f"{doc} has no {BEGIN} ... {END} block to fill")
        page = block.sub(lambda _: f"{BEGIN}\n{markdown}{END}", doc.read_text())
    write_files_atomic({out / f"{STEM}.csv": to_csv(frame), out / f"{STEM}.md": markdown})
    if doc is not None and page is not None:
        write_text_atomic(doc, page)
    print(markdown, end="")
    return frame


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("results_dir", nargs="?", default="results")
    parser.add_argument("--doc", type=Path, default=None, help="a page with the block to fill")
    args = parser.parse_args(argv)
    write_backend_table(args.results_dir, args.doc)


if __name__ == "__main__":
    main()
