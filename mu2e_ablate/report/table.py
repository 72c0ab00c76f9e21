"""The ablation table, from run records alone.

Runs are grouped by ``group_id`` (their config without the seed). A group whose policy,
reward, alpha, algorithm and state match a row of the paper's table takes that row's
name; other groups are named by the config keys in which they differ from the others.

Per group and metric (``vs_pid``, ``vs_noise`` in %): the mean over seeds and a 95 %
bootstrap confidence interval over seeds (``scipy.stats.bootstrap``, BCa, 9,999
resamples, fixed generator; percentile method where BCa is undefined, none with one
seed). ``p_vs_headline``: two-sided paired t-test (``scipy.stats.ttest_rel``) of the
row's ``vs_pid`` against the headline row's on the seeds both have; pairing by seed
removes the seed-to-seed spread that both rows share (same spills, same PID).
"""

from __future__ import annotations

import json
import math
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from mu2e_ablate.experiment.records import RECORD, read_record
from mu2e_ablate.util.atomic import write_text_atomic

PAPER_ROWS: dict[str, tuple[str, str, float | None, str, str]] = {
    "ema01": ("pid", "ema", 0.1, "ppo", "pid_act"),
    "nn": ("nn", "ema", 0.5, "ppo", "pid_act"),
    "ema09": ("pid", "ema", 0.9, "ppo", "pid_act"),
    "sum": ("pid", "sum", None, "ppo", "pid_act"),
    "no_act": ("pid", "ema", 0.5, "ppo", "pid"),
    "cd_over1": ("pid", "ema", 0.5, "ppo", "cd_over1"),
    "sac": ("pid", "ema", 0.5, "sac", "pid_act"),
    "headline": ("pid", "ema", 0.5, "ppo", "pid_act"),
}
LATEX_NAMES = {
    "policy": {"pid": "PID", "nn": "NN"},
    "algo": {"ppo": "PPO", "sac": "SAC"},
    "state": {"pid_act": "P, I, D, Act", "pid": "P, I, D", "cd_over1": "CD, Over-1, P, Act"},
}
AXES = ("policy", "reward", "alpha", "algo", "state")


@dataclass
class Records:
    done: list[dict[str, Any]]
    failed: list[dict[str, Any]]


def load_records(results_dir: str | Path) -> Records:
    """All run records under ``results_dir/runs``; a corrupt one raises ``RecordError``."""
    runs = Path(results_dir) / "runs"
    if not runs.is_dir():
        raise FileNotFoundError(f"no run records under {runs}: run a sweep first (make table)")
    done, failed = [], []
    for path in sorted(runs.glob(f"*/{RECORD}")):
        record = read_record(path)
        (done if record["status"] == "done" else failed).append(record)
    return Records(done, failed)


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for key, value in node.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: json.dumps(node) if isinstance(node, list) else node}


ROW_OF_AXES = {axes: name for name, axes in PAPER_ROWS.items()}


def _row_name(record: dict[str, Any]) -> str | None:
    return ROW_OF_AXES.get(tuple(record[a] for a in AXES))


def mean_ci(values: np.ndarray) -> tuple[float, float, float]:
    """Mean and 95 % bootstrap CI over seeds (NaN CI with fewer than 2 seeds)."""
    values = np.asarray(values, dtype=float)
    mean = float(values.mean()) if values.size else math.nan
    if values.size < 2:
        return mean, math.nan, math.nan
    if np.allclose(values, values[0]):  # no spread: the bootstrap is degenerate
        return mean, mean, mean
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = stats.bootstrap((values,), np.mean, confidence_level=0.95, n_resamples=9999,
                                  method=method, rng=np.random.default_rng(0))
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if math.isfinite(low) and math.isfinite(high):
            return mean, low, high
    return mean, math.nan, math.nan


def paired_p(row: dict[int, float], headline: dict[int, float]) -> float:
    seeds = sorted(set(row) & set(headline))
    if len(seeds) < 2:
        return math.nan
    a, b = np.array([row[s] for s in seeds]), np.array([headline[s] for s in seeds])
    if np.allclose(a, b):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(stats.ttest_rel(a, b).pvalue)


def aggregate(records: Records) -> pd.DataFrame:
    """One row per group of runs, paper rows first in the paper's order, headline last."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for record in records.done:
        groups[record["group_id"]].append(record)
    failed_by_group: dict[str, list[int]] = defaultdict(list)
    for record in records.failed:
        failed_by_group[record.get("group_id", "?")].append(record.get("seed"))
    if not groups:
        raise FileNotFoundError(f"no done run records to aggregate ({len(records.failed)} failed): rerun the sweep to retry them")
    flat = {gid: _flatten({k: v for k, v in recs[0]["config"].items() if k not in ("seed", "results_dir")})
            for gid, recs in groups.items()}
    keys = sorted({k for f in flat.values() for k in f})
    varied = [k for k in keys if len({json.dumps(f.get(k), default=str) for f in flat.values()}) > 1]
    all_seeds = sorted({r["seed"] for recs in groups.values() for r in recs})
    rows = []
    for gid, recs in groups.items():
        first = recs[0]
        name = _row_name(first)
        rows.append({"group_id": gid, "paper_row": name, "first": first, "recs": recs})
    # Name groups: the paper row if unique, else the paper row (or axes) plus what differs.
    counts = defaultdict(int)
    for row in rows:
        counts[row["paper_row"]] += 1
    for row in rows:
        diff = ", ".join(f"{k}={flat[row['group_id']].get(k)}" for k in varied
                         if not k.startswith(("policy.", "reward.", "algo.", "state.", "experiment")))
        base = row["paper_row"] or "/".join(str(row["first"][a]) for a in AXES if row["first"][a] is not None)
        row["row"] = base if (row["paper_row"] and counts[row["paper_row"]] == 1) or not diff else f"{base} [{diff}]"
    headline = next((r for r in rows if r["row"] == "headline"), None)
    headline_vs_pid = {r["seed"]: r["vs_pid"] for r in headline["recs"]} if headline else {}
    table = []
    for row in rows:
        recs = sorted(row["recs"], key=lambda r: r["seed"])
        first = row["first"]
        vs_pid = np.array([r["vs_pid"] for r in recs])
        vs_noise = np.array([r["vs_noise"] for r in recs])
        p_mean, p_lo, p_hi = mean_ci(vs_pid)
        n_mean, n_lo, n_hi = mean_ci(vs_noise)
        seeds = [r["seed"] for r in recs]
        p = paired_p({r["seed"]: r["vs_pid"] for r in recs}, headline_vs_pid) if row is not headline else math.nan
        table.append({
            "row": row["row"], "policy": first["policy"], "reward": first["reward"], "alpha": first["alpha"],
            "algo": first["algo"], "state": first["state"], "n_seeds": len(recs),
            "vs_pid_mean": p_mean, "vs_pid_ci_low": p_lo, "vs_pid_ci_high": p_hi,
            "vs_noise_mean": n_mean, "vs_noise_ci_low": n_lo, "vs_noise_ci_high": n_hi,
            "sdf_agent_mean": float(np.mean([r["sdf_agent"] for r in recs])),
            "sdf_pid_mean": float(np.mean([r["sdf_pid"] for r in recs])),
            "sdf_noise_mean": float(np.mean([r["sdf_noise"] for r in recs])),
            "p_vs_headline": p, "significant_vs_headline": bool(p < 0.05) if math.isfinite(p) else False,
            "seeds": " ".join(map(str, seeds)),
            "missing_seeds": " ".join(str(s) for s in all_seeds if s not in seeds and s not in failed_by_group.get(row["group_id"], [])),
            "failed_seeds": " ".join(str(s) for s in sorted(failed_by_group.get(row["group_id"], []))),
            "timesteps": int(np.mean([r["timesteps"] for r in recs])),
            "group_id": row["group_id"],
        })
    order = {name: i for i, name in enumerate(PAPER_ROWS)}
    frame = pd.DataFrame(table)
    # Paper rows in the paper's order, then any other groups, the headline last.
    frame["_order"] = [100.0 if r == "headline" else order.get(r, 50.0) for r in frame["row"]]
    frame = frame.sort_values(["_order", "row"]).drop(columns="_order").reset_index(drop=True)
    return frame


def _fmt(mean: float, low: float, high: float, bold: bool) -> str:
    if not math.isfinite(mean):
        return "--"
    value = f"{mean:+.2f}"
    ci = f"[{low:+.2f}, {high:+.2f}]" if math.isfinite(low) and math.isfinite(high) else ""
    body = rf"\textbf{{{value}}}" if bold else value
    return f"${body}$" + (rf" {{\scriptsize ${ci}$}}" if ci else "")


def to_latex(frame: pd.DataFrame) -> str:
    """Booktabs table in the paper's layout; headline row last, in bold; dagger = p < 0.05."""
    lines = [
        r"\begin{tabular}{llllll}",
        r"\toprule",
        r"v.s. PID (\%) & v.s. Noise (\%) & Policy Network & Reward Func. & RL Algorithm & State \\",
        r"\midrule",
    ]
    for _, r in frame.iterrows():
        bold = r["row"] == "headline"
        reward = r"$-$SUM" if r["reward"] == "sum" else rf"$-$EMA($\alpha={r['alpha']:g}$)"
        dagger = r"$^\dagger$" if r["significant_vs_headline"] else ""
        cells = [
            _fmt(r["vs_pid_mean"], r["vs_pid_ci_low"], r["vs_pid_ci_high"], bold) + dagger,
            _fmt(r["vs_noise_mean"], r["vs_noise_ci_low"], r["vs_noise_ci_high"], bold),
            LATEX_NAMES["policy"].get(r["policy"], r["policy"]),
            reward,
            LATEX_NAMES["algo"].get(r["algo"], r["algo"]),
            LATEX_NAMES["state"].get(r["state"], r["state"]),
        ]
        if bold:
            cells[2:] = [rf"\textbf{{{c}}}" for c in cells[2:]]
        lines.append(" & ".join(cells) + r" \\")
    n = int(frame["n_seeds"].max()) if len(frame) else 0
    lines += [
        r"\bottomrule",
        r"\end{tabular}",
        rf"% mean over up to {n} setting seeds, 95\% bootstrap CI in brackets;",
        r"% $^\dagger$: paired t-test against the headline row, p < 0.05.",
    ]
    return "\n".join(lines) + "\n"


def write_tables(results_dir: str | Path) -> pd.DataFrame:
    """Write ``tables/ablation.csv`` and ``tables/ablation.tex``; print the table and gaps."""
    records = load_records(results_dir)
    frame = aggregate(records)
    out = Path(results_dir) / "tables"
    write_text_atomic(out / "ablation.csv", frame.to_csv(index=False))
    write_text_atomic(out / "ablation.tex", to_latex(frame))
    shown = frame[["row", "n_seeds", "vs_pid_mean", "vs_pid_ci_low", "vs_pid_ci_high", "vs_noise_mean",
                   "sdf_agent_mean", "sdf_pid_mean", "sdf_noise_mean", "p_vs_headline"]]
    print(shown.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    for _, r in frame.iterrows():
        if r["missing_seeds"]:
            print(f"missing: row {r['row']} seeds {r['missing_seeds']}")
    for record in records.failed:
        print(f"failed: run {record['run_id']} seed {record.get('seed')}: {record.get('error', '?')}")
    print(f"wrote {out / 'ablation.csv'} and {out / 'ablation.tex'}")
    return frame
