"""Sweeps end to end: the tiny paper sweep, kill -9 and resume, failures, locks, SLURM-style launcher."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from budgets import TINY, cli

from mu2e_ablate.experiment.records import SDF_KEYS

CSV_COLUMNS = [
    "row",
    "policy",
    "reward",
    "alpha",
    "algo",
    "state",
    "n_seeds",
    "vs_pid_mean",
    "vs_pid_ci_low",
    "vs_pid_ci_high",
    "vs_noise_mean",
    "vs_noise_ci_low",
    "vs_noise_ci_high",
    "vs_pidr_mean",
    "vs_pidr_ci_low",
    "vs_pidr_ci_high",
    "vs_ceiling_mean",
    "vs_ceiling_ci_low",
    "vs_ceiling_ci_high",
    "headroom_mean",
    "headroom_ci_low",
    "headroom_ci_high",
    "headroom_captured_mean",
]
PAPER_ROWS = ["ema01", "nn", "ema09", "sum", "no_act", "cd_over1", "sac", "headline"]
ROWS = [
    *PAPER_ROWS,
    "resonator",
    "resonator_sac",
    "bptt_headline",
    "bptt_resonator",
    "ars_resonator",
    "ars_resonator_zero",
    "ars_headline",
    "trpo_resonator",
    "ppo_resonator_sdf",
]
STATS = [
    "p_vs_reference",
    "p_vs_reference_holm",
    "diff_vs_reference_mean",
    "p_signflip_vs_reference",
    "vs_pid_iqm",
    "p_improve_vs_reference",
    "sdf_pidr_mean",
    "sdf_ceiling_mean",
]


TOTAL = 2 * len(ROWS) + 2 * 4
"""Done runs of the tiny paper sweep on 2 seeds: its rows, plus the ceilings of no_act,
cd_over1, nn and ars_resonator_zero (the resonator actor from zero); the other RL rows'
ceilings are the bptt rows."""


def done_records(results: Path) -> list[dict]:
    out = []
    for path in results.glob("runs/*/record.json"):
        record = json.loads(path.read_text())
        if record["status"] == "done":
            out.append(record)
    return out


@pytest.fixture(scope="module")
def paper_sweep(tmp_path_factory) -> Path:
    """An uninterrupted tiny paper sweep over seeds 0 and 1."""
    results = tmp_path_factory.mktemp("paper") / "results"
    proc = cli("sweep", "paper_table", "seed=0,1", f"results_dir={results}", *TINY)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return results


@pytest.mark.slow
def test_tiny_paper_sweep_writes_16_records_a_table_and_figures(paper_sweep):
    records = done_records(paper_sweep)
    assert len(records) == TOTAL
    assert sorted({r["seed"] for r in records}) == [0, 1]
    table = pd.read_csv(paper_sweep / "tables" / "ablation.csv")
    assert list(table.columns[: len(CSV_COLUMNS)]) == CSV_COLUMNS
    assert list(table["row"]) == ROWS and (table["n_seeds"] == 2).all()
    # where the time went: every row and the ceilings, from the records' training times
    by_row = json.loads((paper_sweep / "bench" / "bench.json").read_text())["sweep_paper_table"][
        "train_s_by_row"
    ]
    assert set(by_row) == {*ROWS, "ceiling"} and all(v > 0 for v in by_row.values())
    assert set(STATS) <= set(table.columns)
    # An RL row's ceiling is the BPTT row of its actor: another run, trained before it
    rows = table.set_index("row")
    for rl, bptt in (("headline", "bptt_headline"), ("resonator", "bptt_resonator")):
        assert rows.loc[rl, "sdf_ceiling_mean"] == rows.loc[bptt, "sdf_agent_mean"]
        assert rows.loc[rl, "headroom_mean"] == pytest.approx(
            rows.loc[bptt, "sdf_agent_mean"] - rows.loc[rl, "sdf_pid_mean"]
        )
    # rows that share an actor structure share one ceiling
    shared = rows.loc[["headline", "ema01", "sum", "sac", "bptt_headline"], "sdf_ceiling_mean"]
    assert shared.nunique() == 1
    provenance = json.loads((paper_sweep / "tables" / "ablation.json").read_text())
    assert provenance["reference"] == "headline" and provenance["rows"] == ROWS
    assert len(provenance["code"]) == 1
    tex = (paper_sweep / "tables" / "ablation.tex").read_text()
    assert r"\toprule" in tex and r"\bottomrule" in tex
    body = [line for line in tex.splitlines() if line.endswith(r"\\") and "&" in line][1:]
    assert len(body) == len(ROWS) and r"\textbf" in body[len(PAPER_ROWS) - 1]
    assert r"\textbf" not in "".join(body[: len(PAPER_ROWS) - 1] + body[len(PAPER_ROWS) :])
    assert tex.count(r"\midrule") == 2  # the rows beyond the paper are set apart
    for name in (
        "forest",
        "learning_curves",
        "sdf_vs_alpha",
        "spill_agent",
        "structure_optimiser",
        "curves_by_row",
    ):
        assert (paper_sweep / "figures" / f"{name}.png").stat().st_size > 10_000
        assert (paper_sweep / "figures" / f"{name}.pdf").is_file()


KILL_ROWS = ["headline", "no_act", "resonator"]
"""Rows of the kill -9 sweep: with their ceilings (one is bptt_resonator's run), 12 runs."""


@pytest.mark.slow
def test_kill_9_then_rerun_trains_only_the_missing_runs(paper_sweep, tmp_path):
    sweep = tmp_path / "kill.yaml"
    sweep.write_text(f"experiments: [{', '.join(KILL_ROWS)}]\nseeds: [0, 1]\n")
    results = tmp_path / "results"
    args = ["sweep", str(sweep), f"results_dir={results}", *TINY]
    proc = subprocess.Popen(
        [sys.executable, "-m", "mu2e_ablate", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 600
    while len(done_records(results)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and all its workers, as a crash would
    except ProcessLookupError:  # it already ended (a fast machine): nothing left to kill
        pass
    proc.wait()
    before = {r["run_id"]: r["created"] for r in done_records(results)}
    total = 4 * len(KILL_ROWS)  # rows x 2 seeds, and a ceiling for each
    assert 3 <= len(before) < total
    rerun = cli(*args)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    after = {r["run_id"]: r for r in done_records(results)}
    # the summary counts the sweep's own runs (its rows x 2 seeds), not the extra ceilings
    planned = sum(1 for i in before if after[i]["config"]["row"] in KILL_ROWS)
    rows = 2 * len(KILL_ROWS)
    assert f"{rows} done ({rows - planned} trained, {planned} skipped)" in rerun.stdout
    # the runs done before the kill were not trained again: their records are untouched
    assert len(after) == total and all(
        after[i]["created"] == created for i, created in before.items()
    )
    # resumed or not, a run is the same run: the uninterrupted paper sweep's records agree
    uninterrupted = {r["run_id"]: r for r in done_records(paper_sweep)}
    for rid, record in after.items():
        assert {k: record[k] for k in SDF_KEYS} == {k: uninterrupted[rid][k] for k in SDF_KEYS}


def test_corrupt_record_is_named_in_one_line(tmp_path):
    from mu2e_ablate.experiment.sweep import requested_table

    request, _ = requested_table(["paper_table", "seed=0", f"results_dir={tmp_path}"])
    rid = request.row("headline").run_ids[0]
    path = tmp_path / "runs" / rid / "record.json"
    path.parent.mkdir(parents=True)
    path.write_text(f'{{"run_id": "{rid}", "status": "do')
    proc = cli("table", f"results_dir={tmp_path}")
    assert proc.returncode == 2
    assert str(path) in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_failing_job_is_recorded_the_sweep_goes_on_and_exits_nonzero(tmp_path):
    # One spill with one step per rollout is a PPO configuration SB3 rejects at run time.
    args = [
        "-m",
        "experiment=headline",
        "seed=0",
        "train.spills=1,8",
        "algo.n_steps=1",
        "algo.batch_size=2",
        "algo.n_epochs=2",
        "train.timesteps=80",  # 10 rollouts of 8 one-step spills: 80 minibatches, not 17,200
        f"results_dir={tmp_path}",
        *[a for a in TINY if not a.startswith(("train.spills", "train.timesteps"))],
    ]
    proc = cli(*args)
    assert proc.returncode == 1
    records = [json.loads(p.read_text()) for p in tmp_path.glob("runs/*/record.json")]
    records = [r for r in records if r["algo"] == "ppo"]  # not the ceiling the sweep trained first
    assert sorted(r["status"] for r in records) == ["done", "failed"]
    failed = next(r for r in records if r["status"] == "failed")
    assert failed["run_id"] in proc.stderr and failed["error"]
    again = cli(*args)  # a rerun retries the failed run only
    assert again.returncode == 1 and "1 done (0 trained, 1 skipped), 1 failed" in again.stdout


@pytest.mark.slow
def test_submitit_local_launcher_runs_a_small_sweep(tmp_path):
    proc = cli(
        "-m",
        "experiment=headline",
        "seed=0,1",
        "hydra/launcher=submitit_local",
        f"results_dir={tmp_path}",
        *TINY,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = sorted(r["config"]["row"] for r in done_records(tmp_path))
    assert rows == [
        "ceiling",
        "ceiling",
        "headline",
        "headline",
    ]  # ceilings go through the launcher too


def test_the_paper_tables_ceilings_are_two_launches_whose_product_is_exactly_them(tmp_path):
    from mu2e_ablate.experiment.records import CEILING_ROW, run_id
    from mu2e_ablate.experiment.run import ceiling_config
    from mu2e_ablate.experiment.sweep import (
        ceiling_launches,
        merge_experiments,
        named_sweep,
        plan_sweep,
        sweep_args,
    )

    plan = plan_sweep(
        sweep_args(named_sweep("paper_table"), ["seed=0,1", f"results_dir={tmp_path}"])
    )
    # two launches, not one per actor structure: the bptt rows (labelled as their rows),
    # then the other structures' ceilings (labelled as ceilings)
    rows, ceilings = ceiling_launches(plan)
    assert rows[0] == "experiment=bptt_headline,bptt_resonator" and "seed=0,1" in rows
    assert ceilings[0] == "experiment=nn,no_act,cd_over1,ars_resonator_zero"
    assert f"row={CEILING_ROW}" in ceilings
    wanted = {run_id(r) for r in plan.runs if r.algo.name == "bptt"} | {
        run_id(ceiling_config(r)) for r in plan.runs if r.algo.name != "bptt"
    }
    launched = [r for launch in (rows, ceilings) for r in plan_sweep(launch).runs]
    assert sorted(run_id(r) for r in launched) == sorted(wanted)  # each ceiling once
    assert all(r.algo.name == "bptt" for r in launched)
    # launches that differ in more than the experiment stay apart
    apart = [["experiment=a", "sim=mu2e", "seed=0"], ["experiment=b", "sim=pathological", "seed=0"]]
    assert merge_experiments(apart) == apart
    assert merge_experiments(
        [["experiment=a", "x=1", "seed=0"], ["experiment=b", "x=1", "seed=0"]]
    ) == [["experiment=a,b", "x=1", "seed=0"]]
