"""The worst shift of each row family in a robustness table (``tables/robustness.csv``).

    python tools/robustness_families.py results/tables/robustness.csv

Per family of rows: the row and shift (other than ``nominal``) with the lowest vs PID on
that shift, with its 95 % CI and the row's nominal figure; then each row's own worst shift.
"""

from __future__ import annotations

import sys

import pandas as pd

FAMILIES = {
    "PID-like (P, I, D, Act)": [
        "headline", "ema01", "ema09", "sum", "no_act", "ars_headline", "bptt_headline",
    ],
    "resonator": [
        "resonator", "trpo_resonator", "ars_resonator", "ars_resonator_zero", "bptt_resonator",
        "ppo_resonator_sdf",
    ],
    "MLP": ["nn"],
    "SAC": ["sac", "resonator_sac"],
    "CD, Over-1 state": ["cd_over1"],
    "baselines": ["PID+R", "unregulated"],
}  # fmt: skip
"""Rows of the paper's table and beyond, by actor structure and optimiser."""


def _ci(r: pd.Series) -> str:
    return f"{r.vs_pid_mean:+.2f} [{r.vs_pid_ci_low:+.2f}, {r.vs_pid_ci_high:+.2f}]"


def main(path: str) -> None:
    frame = pd.read_csv(path)
    shifted = frame[frame["shift"] != "nominal"]
    nominal = frame[frame["shift"] == "nominal"].set_index("row")["vs_pid_mean"]
    for family, rows in FAMILIES.items():
        part = shifted[shifted["row"].isin(rows)]
        if part.empty:
            continue
        worst = part.loc[part["vs_pid_mean"].idxmin()]
        print(
            f"{family}: {worst['row']} on {worst['shift']}: {_ci(worst)} "
            f"(nominal {nominal.get(worst['row'], float('nan')):+.2f})"
        )
        for row in rows:
            own = shifted[shifted["row"] == row]
            if not own.empty:
                r = own.loc[own["vs_pid_mean"].idxmin()]
                print(f"    {row}: {r['shift']} {_ci(r)}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/tables/robustness.csv")
