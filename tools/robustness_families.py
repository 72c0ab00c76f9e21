"""The worst shift of each row family in a robustness table (``tables/robustness.csv``).

    python tools/robustness_families.py results/tables/robustness.csv

A family is an actor structure: the rows whose experiment (``conf/experiment/<row>.yaml``,
the user's conf dir first) has the same policy and state, whatever trains it; the baselines
and rows that name no experiment are families of their own. Per family: the row and shift
(other than ``nominal``) with the lowest vs PID on that shift, with its 95 % CI and the row's
nominal figure; then each row's own worst shift, with its algorithm and reward.
"""

from __future__ import annotations

import sys

import pandas as pd

from mu2e_ablate.agents.algorithms import algorithm
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run


def family_of(row: str, kind: str) -> tuple[str, str]:
    """(family, what the row is within it) of one row of the robustness table."""
    if kind != "row":
        return "baselines", "baseline"
    try:
        _, run = compose_run([f"experiment={row}"])
    except ConfigError:
        return "rows of no experiment", "?"
    reads = algorithm(run.algo.name).reads_reward
    reward = f", reward={run.reward.kind}" if reads else ""
    structure = (
        f"policy={run.policy.kind}, state={run.state.name} ({', '.join(run.state.features)})"
    )
    return structure, f"algo={run.algo.name}{reward}"


def families(frame: pd.DataFrame) -> dict[str, dict[str, str]]:
    """Family -> its rows (in table order) -> what each is."""
    out: dict[str, dict[str, str]] = {}
    for row, kind in dict.fromkeys(zip(frame["row"], frame["kind"])):
        family, what = family_of(str(row), str(kind))
        out.setdefault(family, {})[str(row)] = what
    return out


def _ci(r: pd.Series) -> str:
    return f"{r.vs_pid_mean:+.2f} [{r.vs_pid_ci_low:+.2f}, {r.vs_pid_ci_high:+.2f}]"


def main(path: str) -> None:
    frame = pd.read_csv(path)
    shifted = frame[frame["shift"] != "nominal"]
    nominal = frame[frame["shift"] == "nominal"].set_index("row")["vs_pid_mean"]
    for family, rows in families(frame).items():
        part = shifted[shifted["row"].isin(list(rows))]
        if part.empty:
            continue
        worst = part.loc[part["vs_pid_mean"].idxmin()]
        print(
            f"{family}: {worst['row']} on {worst['shift']}: {_ci(worst)} "
            f"(nominal {nominal.get(worst['row'], float('nan')):+.2f})"
        )
        for row, what in rows.items():
            own = shifted[shifted["row"] == row]
            if not own.empty:
                r = own.loc[own["vs_pid_mean"].idxmin()]
                print(f"    {row} ({what}): {r['shift']} {_ci(r)}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/tables/robustness.csv")
