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

from mu2e_ablate.config.paths import SWEEPS_DIR
from mu2e_ablate.experiment.records import (
    CEILING_ROW,
    COMPARISON_KEYS,
    RECORD,
    SDF_KEYS,
    RecordError,
    read_record,
)
from mu2e_ablate.report.latex import to_latex
from mu2e_ablate.util.atomic import write_text_atomic

AXES = ("policy", "reward", "alpha", "algo", "state")


def row_order() -> tuple[list[str], int]:
    """Row names in the order of ``sweeps/paper_table.yaml`` and how many are the paper's."""
    import yaml

    spec = yaml.safe_load((SWEEPS_DIR / "paper_table.yaml").read_text())
    rows = list(spec["experiments"])
    return rows, int(spec.get("paper_rows", len(rows)))


@dataclass
class Records:
    done: list[dict[str, Any]]
    failed: list[dict[str, Any]]
    corrupt: list[str]
    """One line per unreadable record (corrupt, or of another version): counted as missing."""


def load_records(results_dir: str | Path) -> Records:
    """All run records under ``results_dir/runs``; an unreadable one is named in ``corrupt``
    and its run counts as missing."""
    runs = Path(results_dir) / "runs"
    if not runs.is_dir():
        raise RecordError(f"no run records under {runs}: run a sweep first (make table)")
    done: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    corrupt: list[str] = []
    for path in sorted(runs.glob(f"*/{RECORD}")):
        try:
            record = read_record(path)
        except RecordError as err:
            corrupt.append(str(err))
            continue
        (done if record["status"] == "done" else failed).append(record)
    return Records(done, failed, corrupt)


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for key, value in node.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: json.dumps(node) if isinstance(node, list) else node}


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
            res = stats.bootstrap(
                (values,),
                np.mean,
                confidence_level=0.95,
                n_resamples=9999,
                method=method,
                rng=np.random.default_rng(0),
            )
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


def holm(p_values: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (NaN entries stay NaN and do not count)."""
    finite = [(p, i) for i, p in enumerate(p_values) if math.isfinite(p)]
    out = [math.nan] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(finite)):
        running = max(running, min(1.0, (len(finite) - rank) * p))
        out[i] = running
    return out


def sign_flip_p(diff: np.ndarray) -> float:
    """Exact two-sided sign-flip (paired permutation) test of mean(diff) = 0: the share of
    the 2^n sign patterns whose |mean| is at least the observed one."""
    n = diff.size
    if n < 2:
        return math.nan
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1)
    means = np.abs((signs * diff[:, None]).mean(axis=0))
    return float(np.mean(means >= abs(diff.mean()) - 1e-12))


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (scipy.stats.trim_mean, 25 % cut each side)."""
    return float(stats.trim_mean(values, 0.25)) if values.size else math.nan


def _metric(recs: list[dict[str, Any]], key: str) -> np.ndarray:
    return np.array([r[key] if r.get(key) is not None else math.nan for r in recs], dtype=float)


def aggregate(records: Records) -> pd.DataFrame:
    """One row per group of runs: paper rows in the paper's order (headline last of them),
    then the rows beyond the paper; BPTT runs planned only as ceilings are not rows."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for record in records.done:
        groups[record["group_id"]].append(record)
    failed_by_group: dict[str, list[int]] = defaultdict(list)
    for record in records.failed:
        failed_by_group[record.get("group_id", "?")].append(int(record.get("seed", -1)))
    if not groups:
        unreadable = f"; unreadable: {' | '.join(records.corrupt)}" if records.corrupt else ""
        raise RecordError(
            f"no done run records to aggregate ({len(records.failed)} failed{unreadable}): "
            "rerun the sweep to retry them"
        )
    # Name each group by its row label (conf/experiment/<row>.yaml); a group without one
    # by its axes plus the config keys in which it differs from the others.
    flat = {
        gid: _flatten(
            {k: v for k, v in recs[0]["config"].items() if k not in ("seed", "results_dir", "row")}
        )
        for gid, recs in groups.items()
    }
    keys = sorted({k for f in flat.values() for k in f})
    varied = [
        k for k in keys if len({json.dumps(f.get(k), default=str) for f in flat.values()}) > 1
    ]
    labels = {
        gid: next((r["row"] for r in recs if r.get("row") and r["row"] != CEILING_ROW), "")
        for gid, recs in groups.items()
    }
    ceiling_only = {
        gid for gid, recs in groups.items() if all(r.get("row") == CEILING_ROW for r in recs)
    }
    counts: dict[str, int] = defaultdict(int)
    for label in labels.values():
        counts[label] += 1
    names = {}
    for gid, recs in groups.items():
        first = recs[0]
        diff = ", ".join(
            f"{k}={flat[gid].get(k)}"
            for k in varied
            if not k.startswith(
                ("policy.", "reward.", "algo.", "state.", "experiment", "train.", "row")
            )
        )
        base = labels[gid] or "/".join(str(first[a]) for a in AXES if first[a] is not None)
        names[gid] = (
            base if (labels[gid] and counts[labels[gid]] == 1) or not diff else f"{base} [{diff}]"
        )
    headline = next((gid for gid, name in names.items() if name == "headline"), None)
    headline_vs_pid = {r["seed"]: r["vs_pid"] for r in groups[headline]} if headline else {}
    all_seeds = sorted({r["seed"] for recs in groups.values() for r in recs})
    table = []
    for gid, recs in groups.items():
        if gid in ceiling_only:
            continue
        recs = sorted(recs, key=lambda r: r["seed"])
        first = recs[0]
        row: dict[str, Any] = {
            "row": names[gid],
            "policy": first["policy"],
            "reward": first["reward"],
            "alpha": first["alpha"],
            "algo": first["algo"],
            "state": first["state"],
            "n_seeds": len(recs),
        }
        for metric in COMPARISON_KEYS:
            values = _metric(recs, metric)
            mean, low, high = mean_ci(values[np.isfinite(values)])  # headroom_captured may be None
            row.update({f"{metric}_mean": mean, f"{metric}_ci_low": low, f"{metric}_ci_high": high})
        row["vs_pid_iqm"] = iqm(_metric(recs, "vs_pid"))
        for key in SDF_KEYS:
            row[f"{key}_mean"] = float(np.nanmean(_metric(recs, key)))
        mine = {r["seed"]: r["vs_pid"] for r in recs}
        shared = sorted(set(mine) & set(headline_vs_pid))
        diff_seeds = np.array([mine[s] - headline_vs_pid[s] for s in shared])
        own = gid == headline
        d_mean, d_low, d_high = (
            mean_ci(diff_seeds) if not own and diff_seeds.size else (math.nan,) * 3
        )
        row.update(
            {
                "p_vs_headline": paired_p(mine, headline_vs_pid) if not own else math.nan,
                "diff_vs_headline_mean": d_mean,
                "diff_vs_headline_ci_low": d_low,
                "diff_vs_headline_ci_high": d_high,
                "p_signflip_vs_headline": sign_flip_p(diff_seeds) if not own else math.nan,
                "p_improve_vs_headline": float(np.mean(diff_seeds > 0))
                if not own and diff_seeds.size
                else math.nan,
                "seeds": " ".join(str(r["seed"]) for r in recs),
                "missing_seeds": " ".join(
                    str(s)
                    for s in all_seeds
                    if s not in mine and s not in failed_by_group.get(gid, [])
                ),
                "failed_seeds": " ".join(str(s) for s in sorted(failed_by_group.get(gid, []))),
                "timesteps": int(np.mean([r["timesteps"] for r in recs])),
                "group_id": gid,
            }
        )
        table.append(row)
    frame = pd.DataFrame(table)
    frame.insert(
        frame.columns.get_loc("p_vs_headline") + 1,
        "p_vs_headline_holm",
        holm(list(frame["p_vs_headline"])),
    )
    frame.insert(
        frame.columns.get_loc("p_vs_headline_holm") + 1,
        "significant_vs_headline",
        [bool(p < 0.05) if math.isfinite(p) else False for p in frame["p_vs_headline_holm"]],
    )
    order, n_paper = row_order()
    position = {name: i for i, name in enumerate(order)}
    # Paper rows in the paper's order with the headline last of them, then the rest.
    frame["beyond_paper"] = [position.get(r, len(order)) >= n_paper for r in frame["row"]]
    frame["_order"] = [
        n_paper - 0.5 if r == "headline" else position.get(r, len(order)) for r in frame["row"]
    ]
    return frame.sort_values(["_order", "row"]).drop(columns="_order").reset_index(drop=True)


def write_tables(results_dir: str | Path) -> pd.DataFrame:
    """Write ``tables/ablation.csv`` and ``tables/ablation.tex``; print the table and gaps."""
    records = load_records(results_dir)
    frame = aggregate(records)
    out = Path(results_dir) / "tables"
    write_text_atomic(out / "ablation.csv", frame.to_csv(index=False))
    features = {r["group_id"]: list(r["features"]) for r in records.done}
    write_text_atomic(out / "ablation.tex", to_latex(frame, features))
    shown = frame[
        [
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
            "p_vs_headline_holm",
        ]
    ]
    print(shown.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    for _, r in frame.iterrows():
        if r["missing_seeds"]:
            print(f"missing: row {r['row']} seeds {r['missing_seeds']}")
    for line in records.corrupt:
        print(f"unreadable (counts as missing): {line}")
    for record in records.failed:
        print(
            f"failed: run {record['run_id']} seed {record.get('seed')}: {record.get('error', '?')}"
        )
    print(f"wrote {out / 'ablation.csv'} and {out / 'ablation.tex'}")
    return frame
