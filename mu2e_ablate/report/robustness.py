"""The robustness table and heatmap: every row of a request, on every shift, against the PID
on that same shift.

Per row and shift, over the row's seeds: the agent's mean SDF, and its improvement over the
tuned PID on the shifted simulator (``vs_pid``, %) and over PID+R there, each with the 95 %
bootstrap CI of ``report.stats.mean_ci``; ``vs_nominal`` is how much the agent's own SDF
moves from the nominal simulator (%). Below the rows: PID+R and the unregulated spill on
each shift (the baselines of each seed's first row), against the PID.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pandas as pd

from mu2e_ablate.experiment.record_sets import code_versions
from mu2e_ablate.experiment.requests import TableRequest
from mu2e_ablate.report.latex import ci_cell, latex_escape
from mu2e_ablate.report.markdown import ci_text, md_text, records_stamp
from mu2e_ablate.report.spills import save_figure
from mu2e_ablate.report.stats import mean_ci
from mu2e_ablate.report.table import to_csv
from mu2e_ablate.task.metrics import vs_pid
from mu2e_ablate.util.atomic import write_files_atomic
from mu2e_ablate.util.provenance import code_fingerprint, cpu_model, utc_now

BASELINES = {"PID+R": "sdf_pidr", "unregulated": "sdf_noise"}
"""Baseline rows below the table's rows: label -> the entry's SDF key."""
FIXED_OF = {"sdf_agent": "sdf_agent_fixed", "sdf_pidr": "sdf_pidr_fixed"}
"""The entry key of a controller's fixed-point build (``deploy``)."""


def _line(
    label: str,
    shift: str,
    kind: str,
    agent: dict[int, float],
    pid: dict[int, float],
    pidr: dict[int, float],
    nominal: dict[int, float],
    fixed: dict[int, float | None] | None = None,
) -> dict[str, Any]:
    seeds = sorted(agent)
    fixed = fixed or {}
    out: dict[str, Any] = {"row": label, "shift": shift, "kind": kind, "n_seeds": len(seeds)}
    out["sdf_mean"] = float(np.mean([agent[s] for s in seeds])) if seeds else math.nan
    metrics = {
        "vs_pid": [vs_pid(agent[s], pid[s]) for s in seeds],
        "vs_pidr": [vs_pid(agent[s], pidr[s]) for s in seeds],
        "vs_nominal": [vs_pid(agent[s], nominal[s]) for s in seeds if s in nominal],
        # SDF lost by the fixed-point build at the deploy config's words [%] (vs_pid < 0: a loss)
        "fixed_loss": [-vs_pid(f, agent[s]) for s in seeds if (f := fixed.get(s)) is not None],
    }
    for name, values in metrics.items():
        mean, low, high = mean_ci(np.array(values, dtype=float))
        out.update({f"{name}_mean": mean, f"{name}_ci_low": low, f"{name}_ci_high": high})
    out["seeds"] = " ".join(map(str, seeds))
    return out


def robustness_frame(
    request: TableRequest, shifts: Sequence[Any], entries: dict[tuple[str, str], dict[str, Any]]
) -> pd.DataFrame:
    """One line per (row, shift), rows in the request's order then the baselines; shifts in
    the order given. ``entries``: (shift name, run id) -> cache entry."""
    lines = []
    first_of_seed: dict[int, str] = {}  # each seed's baselines come from its first row's run
    for row in request.rows:
        for seed, rid in zip(row.seeds, row.run_ids):
            if (shifts[0].name, rid) in entries:
                first_of_seed.setdefault(seed, rid)
    nominal_name = "nominal" if any(s.name == "nominal" for s in shifts) else None

    def per_seed(rids: dict[int, str], shift: str, key: str) -> dict[int, Any]:
        return {
            seed: entries[(shift, rid)].get(key)
            for seed, rid in rids.items()
            if (shift, rid) in entries
        }

    for row in request.rows:
        rids = {
            seed: rid
            for seed, rid in zip(row.seeds, row.run_ids)
            if (shifts[0].name, rid) in entries
        }
        nominal = per_seed(rids, nominal_name, "sdf_agent") if nominal_name else {}
        for shift in shifts:
            lines.append(
                _line(
                    row.label,
                    shift.name,
                    "row",
                    per_seed(rids, shift.name, "sdf_agent"),
                    per_seed(rids, shift.name, "sdf_pid"),
                    per_seed(rids, shift.name, "sdf_pidr"),
                    nominal,
                    per_seed(rids, shift.name, "sdf_agent_fixed"),
                )
            )
    for label, key in BASELINES.items():
        nominal = per_seed(first_of_seed, nominal_name, key) if nominal_name else {}
        for shift in shifts:
            lines.append(
                _line(
                    label,
                    shift.name,
                    "baseline",
                    per_seed(first_of_seed, shift.name, key),
                    per_seed(first_of_seed, shift.name, "sdf_pid"),
                    per_seed(first_of_seed, shift.name, "sdf_pidr"),
                    nominal,
                    per_seed(first_of_seed, shift.name, FIXED_OF[key]) if key in FIXED_OF else None,
                )
            )
    frame = pd.DataFrame(lines)
    pid_sdf = {
        shift.name: float(np.mean(list(per_seed(first_of_seed, shift.name, "sdf_pid").values())))
        for shift in shifts
    }
    frame["sdf_pid_mean"] = frame["shift"].map(pid_sdf)
    return frame


def _wide(frame: pd.DataFrame, shifts: Sequence[str], cell: Any) -> list[list[str]]:
    out = []
    for label in dict.fromkeys(frame["row"]):
        part = frame[frame["row"] == label].set_index("shift")
        out.append([label, *(cell(part.loc[s]) for s in shifts)])
    return out


def worst_shifts(frame: pd.DataFrame) -> dict[str, str]:
    """Per row, the shift (other than the nominal one) of its lowest vs PID, with its CI."""
    out = {}
    shifted = frame[frame["shift"] != "nominal"]
    for label in dict.fromkeys(shifted["row"]):
        part = shifted[shifted["row"] == label]
        if part["vs_pid_mean"].notna().any():
            r = part.loc[part["vs_pid_mean"].idxmin()]
            ci = ci_text(r["vs_pid_mean"], r["vs_pid_ci_low"], r["vs_pid_ci_high"], 1)
            out[label] = f"{r['shift']}: {ci}"
    return out


def robustness_markdown(
    frame: pd.DataFrame, shifts: Sequence[Any], provenance: dict[str, Any]
) -> str:
    """The vs-PID table (rows x shifts) with CIs and each row's worst shift, the PID's own
    SDF per shift, the shifts described, and a stamp of its making."""
    names = [s.name for s in shifts]
    machines = provenance.get("machines", [])
    lines = [
        f"# `{provenance['request']}` on shifted simulators: vs PID on each shift [%]",
        "",
        records_stamp("robustness", provenance)
        + f"; scored by code `{provenance['current_code']}` on {'; '.join(machines) or 'a machine'}.",
        "Each controller as trained and tuned on the nominal simulator, scored on the shifted "
        "one; the PID and PID+R are not retuned. Mean over seeds with its 95 % bootstrap CI of "
        "100 (SDF - SDF_PID) / SDF_PID, the PID on the same shift and spills.",
        "",
        "| row | " + " | ".join(names) + " | worst shift |",
        "|---" * (len(names) + 2) + "|",
    ]
    worst = worst_shifts(frame)
    for cells in _wide(
        frame,
        names,
        lambda r: ci_text(r["vs_pid_mean"], r["vs_pid_ci_low"], r["vs_pid_ci_high"], 1),
    ):
        cells = [md_text(cells[0]), *cells[1:], worst.get(cells[0], "")]
        lines.append("| " + " | ".join(cells) + " |")
    pid = frame.drop_duplicates("shift").set_index("shift")["sdf_pid_mean"]
    lines += [
        "",
        "The tuned PID's own SDF on each shift:",
        "",
        "| | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
        "| tuned PID | " + " | ".join(f"{pid[n]:.3f}" for n in names) + " |",
    ]
    fixed = frame[frame["fixed_loss_mean"].notna()]
    if len(fixed):
        lines += [
            "",
            "SDF lost by each controller's fixed-point build (`deploy`: "
            f"{provenance.get('deploy', 'the deploy config')}) on each shift [%]: "
            "100 (SDF float - SDF fixed) / SDF float, mean over seeds with its 95 % CI "
            "(docs/deployment.md):",
            "",
            "| row | " + " | ".join(names) + " |",
            "|---" * (len(names) + 1) + "|",
        ]
        for cells in _wide(
            fixed,
            names,
            lambda r: ci_text(
                r["fixed_loss_mean"], r["fixed_loss_ci_low"], r["fixed_loss_ci_high"], 3
            ),
        ):
            lines.append("| " + " | ".join([md_text(cells[0]), *cells[1:]]) + " |")
    lines += ["", "Shifts:", ""]
    lines += [f"- `{s.name}`: {s.description}" for s in shifts]
    return "\n".join(lines) + "\n"


def robustness_latex(frame: pd.DataFrame, shifts: Sequence[Any]) -> str:
    """Booktabs table, rows x shifts, cells vs PID on that shift [%] with their CIs."""
    names = [s.name for s in shifts]
    lines = [
        r"\begin{tabular}{l" + "l" * len(names) + "}",
        r"\toprule",
        "row & " + " & ".join(latex_escape(n) for n in names) + r" \\",
        r"\midrule",
    ]
    baseline_started = False
    for cells in _wide(
        frame,
        names,
        lambda r: ci_cell(r["vs_pid_mean"], r["vs_pid_ci_low"], r["vs_pid_ci_high"], False),
    ):
        if cells[0] in BASELINES and not baseline_started:
            lines.append(r"\midrule")
            baseline_started = True
        lines.append(" & ".join([latex_escape(cells[0]), *cells[1:]]) + r" \\")
    lines += [
        r"\bottomrule",
        r"\end{tabular}",
        r"% v.s. the tuned PID on the same shifted simulator (\%), mean over setting seeds, 95\% bootstrap CI;",
        r"% every controller as trained and tuned on the nominal simulator (nothing retuned).",
    ]
    return "\n".join(lines) + "\n"


def heatmap(
    frame: pd.DataFrame, shifts: Sequence[str], path: Path, clip: float = 25.0
) -> list[Path]:
    """Rows x shifts, coloured by vs PID on that shift (clipped at +-``clip`` %), numbers in the cells."""
    matplotlib.use("Agg")
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.figure import Figure

    labels = list(dict.fromkeys(frame["row"]))
    table = frame.pivot(index="row", columns="shift", values="vs_pid_mean").loc[
        labels, list(shifts)
    ]
    values = table.to_numpy(dtype=float)
    fig = Figure(figsize=(1.0 + 0.85 * len(shifts), 0.8 + 0.32 * len(labels)))
    ax = fig.add_subplot()
    image = ax.imshow(
        np.clip(values, -clip, clip),
        cmap="RdBu",
        norm=TwoSlopeNorm(vcenter=0.0, vmin=-clip, vmax=clip),
        aspect="auto",
    )
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            v = values[i, j]
            if math.isfinite(v):
                ax.text(
                    j,
                    i,
                    f"{v:+.1f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="white" if abs(v) > 0.6 * clip else "black",
                )
    ax.set_xticks(range(len(shifts)), list(shifts), rotation=35, ha="right", fontsize=8)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    n_rows = int((frame["kind"] == "row").sum() / max(len(shifts), 1))
    if n_rows < len(labels):
        ax.axhline(n_rows - 0.5, color="black", lw=1.0)
    colorbar = fig.colorbar(image, ax=ax, fraction=0.04, pad=0.02)
    colorbar.set_label(f"vs PID on that shift [%] (colour clipped at ±{clip:g})", fontsize=8)
    ax.set_title("Trained on the nominal simulator, scored on shifted ones", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _deploy_text(entries: dict[tuple[str, str], dict[str, Any]]) -> str:
    """The fixed-point build the entries' ``sdf_*_fixed`` are of, in a few words."""
    builds = {
        json.dumps(e.get("deploy"), sort_keys=True) for e in entries.values() if e.get("deploy")
    }
    if len(builds) != 1:
        return f"{len(builds)} builds"
    d = json.loads(builds.pop())
    return (
        f"{d['data_bits']}-bit data, {d['coef_bits']}-bit coefficients, {d['acc_bits']}-bit "
        f"accumulators, {d['rounding']}, {d['realisation']} resonators"
    )


def write_robustness(
    results_dir: str | Path,
    request: TableRequest,
    shifts: Sequence[Any],
    subjects: Sequence[Any],
    entries: dict[tuple[str, str], dict[str, Any]],
) -> pd.DataFrame:
    """Write ``tables/robustness.{csv,tex,md,json}`` (``tables/<sweep>_robustness.*`` for a
    sweep other than the paper's table) as one unit, and the heatmap under ``figures/``."""
    results_dir = Path(results_dir)
    frame = robustness_frame(request, shifts, entries)
    stem = "robustness" if request.stem == "ablation" else f"{request.stem}_robustness"
    provenance = {
        "request": request.name,
        "rows": [r.label for r in request.rows],
        "shifts": {
            s.name: {"key": s.key, "description": s.description, "spec": s.spec()} for s in shifts
        },
        "code": code_versions([s.record for s in subjects]),
        "machines": [f"{cpu_model()}, {os.cpu_count()} cores"],
        "current_code": code_fingerprint(),
        "reuse_records": request.reuse_records,
        "deploy": _deploy_text(entries),
        "created": utc_now(),
    }
    out = results_dir / "tables"
    write_files_atomic(
        {
            out / f"{stem}.csv": to_csv(frame),
            out / f"{stem}.tex": robustness_latex(frame, shifts),
            out / f"{stem}.md": robustness_markdown(frame, shifts, provenance),
            out / f"{stem}.json": json.dumps(provenance, indent=2, default=list) + "\n",
        }
    )
    figures = results_dir / "figures"
    if request.stem != "ablation":
        figures = figures / request.stem
    heatmap(frame, [s.name for s in shifts], figures / "robustness")
    names = [s.name for s in shifts]
    wide = frame.pivot(index="row", columns="shift", values="vs_pid_mean")
    wide = wide.loc[list(dict.fromkeys(frame["row"])), names]
    print("vs PID on each shift [%], mean over seeds:")
    print(wide.to_string(float_format=lambda v: f"{v:+.2f}"))
    print(f"wrote {out / stem}.{{csv,tex,md,json}} and {figures / 'robustness'}.{{png,pdf}}")
    return frame
