"""Sweeps end to end: a tiny sweep of 4 rows (the paper table's rows only planned), kill -9
and resume, failures, locks, SLURM-style launcher."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from budgets import SERIAL, TINY, cli, fake_record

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


TOTAL = 2 * len(ROWS) + 2 * 3
"""Runs of the paper sweep on 2 seeds: its rows, plus the ceilings of no_act, cd_over1 and
nn; the other RL rows' ceilings are the bptt rows (ars_resonator_zero's too: a ceiling
starts from the PID and from zero whatever the run's start)."""

TINY_ROWS = ["ema01", "no_act", "headline", "bptt_headline"]
"""Rows of the tiny sweep that is trained (``tiny_sweep``): three of the paper's (two EMA
weights, for the alpha figure; an actor without Act, whose ceiling is no row) with the
headline, the reference, last among them in bold, then a row beyond the paper: the BPTT row
that is the ceiling of ema01 and of the headline."""
TINY_PAPER_ROWS = 3
TINY_TOTAL = 2 * len(TINY_ROWS) + 2 * 1
"""Done runs of the tiny sweep on 2 seeds: its rows, plus the ceiling of no_act."""
TINY_SWEEP = f"""description: the tiny sweep of tests/test_sweep.py
experiments: [{", ".join(TINY_ROWS)}]
reference: headline
paper_rows: {TINY_PAPER_ROWS}
seeds: [0, 1]
"""


def done_records(results: Path) -> list[dict]:
    out = []
    for path in results.glob("runs/*/record.json"):
        record = json.loads(path.read_text())
        if record["status"] == "done":
            out.append(record)
    return out


def tuned_pid(tiny_sweep: Path, results: Path) -> None:
    """``results`` given the tiny sweep's tuned PID gains and PID+R weights (``pid/``, keyed by
    what their tuning reads, the same budget here): the tests below train rows, not tunings."""
    shutil.copytree(tiny_sweep / "pid", results / "pid")


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory, pid_results) -> Path:
    """An uninterrupted tiny sweep (``TINY_SWEEP``, named ``tiny``) over seeds 0 and 1, on
    ``pid_results``' tuned PID gains (the session's: no tuning of its own)."""
    root = tmp_path_factory.mktemp("tiny")
    sweep = root / "tiny.yaml"
    sweep.write_text(TINY_SWEEP)
    results = root / "results"
    shutil.copytree(pid_results / "pid", results / "pid")
    proc = cli("sweep", str(sweep), f"results_dir={results}", *TINY, SERIAL)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return results


@pytest.mark.slow
def test_tiny_sweep_writes_its_records_a_table_and_figures(tiny_sweep):
    records = done_records(tiny_sweep)
    assert len(records) == TINY_TOTAL
    assert sorted({r["seed"] for r in records}) == [0, 1]
    table = pd.read_csv(tiny_sweep / "tables" / "tiny.csv")
    assert list(table.columns[: len(CSV_COLUMNS)]) == CSV_COLUMNS
    assert list(table["row"]) == TINY_ROWS and (table["n_seeds"] == 2).all()
    # where the time went: every row and the ceilings, from the records' training times
    by_row = json.loads((tiny_sweep / "bench" / "bench.json").read_text())["sweep_tiny"][
        "train_s_by_row"
    ]
    assert set(by_row) == {*TINY_ROWS, "ceiling"} and all(v > 0 for v in by_row.values())
    assert set(STATS) <= set(table.columns)
    # An RL row's ceiling is the BPTT row of its actor: another run, trained before it (the
    # paper table's RL rows and their BPTT rows, planned: test_the_paper_tables_ceilings_...)
    rows = table.set_index("row")
    assert rows.loc["headline", "sdf_ceiling_mean"] == rows.loc["bptt_headline", "sdf_agent_mean"]
    assert rows.loc["headline", "headroom_mean"] == pytest.approx(
        rows.loc["bptt_headline", "sdf_agent_mean"] - rows.loc["headline", "sdf_pid_mean"]
    )
    # rows that share an actor structure share one ceiling
    shared = rows.loc[["headline", "ema01", "bptt_headline"], "sdf_ceiling_mean"]
    assert shared.nunique() == 1
    provenance = json.loads((tiny_sweep / "tables" / "tiny.json").read_text())
    assert provenance["reference"] == "headline" and provenance["rows"] == TINY_ROWS
    assert len(provenance["code"]) == 1
    tex = (tiny_sweep / "tables" / "tiny.tex").read_text()
    assert r"\toprule" in tex and r"\bottomrule" in tex
    body = [line for line in tex.splitlines() if line.endswith(r"\\") and "&" in line][1:]
    assert len(body) == len(TINY_ROWS) and r"\textbf" in body[TINY_PAPER_ROWS - 1]
    assert r"\textbf" not in "".join(body[: TINY_PAPER_ROWS - 1] + body[TINY_PAPER_ROWS:])
    assert tex.count(r"\midrule") == 2  # the rows beyond the paper are set apart
    for name in (
        "forest",
        "learning_curves",
        "sdf_vs_alpha",
        "spill_agent",
        "structure_optimiser",
        "curves_by_row",
    ):
        assert (tiny_sweep / "figures" / "tiny" / f"{name}.png").stat().st_size > 10_000
        assert (tiny_sweep / "figures" / "tiny" / f"{name}.pdf").is_file()


KILL_ROWS = ["headline", "no_act"]
"""Rows of the kill -9 sweep: with their ceilings (the headline's is bptt_headline's run),
8 runs, each one of the tiny sweep's."""
CEILINGS = ("bptt_headline", "ceiling")
"""The rows of the tiny sweep's records that are the kill -9 sweep's ceilings."""


@pytest.mark.slow
def test_kill_9_then_rerun_trains_only_the_missing_runs(tiny_sweep, tmp_path):
    sweep = tmp_path / "kill.yaml"
    sweep.write_text(f"experiments: [{', '.join(KILL_ROWS)}]\nseeds: [0, 1]\n")
    results = tmp_path / "results"
    tuned_pid(tiny_sweep, results)
    # The ceilings (bptt_headline's runs and no_act's own) done before the sweep starts, as
    # the uninterrupted sweep left them: the sweep trains the 4 rows' runs, and is killed
    # after the first of them (a record of this sweep, not a copy) is done.
    ceilings = [r["run_id"] for r in done_records(tiny_sweep) if r["config"]["row"] in CEILINGS]
    assert len(ceilings) == 4
    for rid in ceilings:
        shutil.copytree(tiny_sweep / "runs" / rid, results / "runs" / rid)
    args = ["sweep", str(sweep), f"results_dir={results}", *TINY, SERIAL]
    proc = subprocess.Popen(
        [sys.executable, "-m", "mu2e_ablate", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 600
    while len(done_records(results)) < 5 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and all its workers, as a crash would
    except ProcessLookupError:  # it already ended (a fast machine): nothing left to kill
        pass
    proc.wait()
    before = {r["run_id"]: r["created"] for r in done_records(results)}
    total = 4 * len(KILL_ROWS)  # rows x 2 seeds, and a ceiling for each
    assert 5 <= len(before) < total
    rerun = cli(*args)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    after = {r["run_id"]: r for r in done_records(results)}
    # the summary counts the sweep's own runs (its rows x 2 seeds), not the extra ceilings
    planned = sum(1 for i in before if after[i]["config"]["row"] in KILL_ROWS)
    assert planned >= 1
    rows = 2 * len(KILL_ROWS)
    assert f"{rows} done ({rows - planned} trained, {planned} skipped)" in rerun.stdout
    # the runs done before the kill were not trained again: their records are untouched
    assert len(after) == total and all(
        after[i]["created"] == created for i, created in before.items()
    )
    # resumed or not, a run is the same run: the uninterrupted tiny sweep's records agree
    uninterrupted = {r["run_id"]: r for r in done_records(tiny_sweep)}
    for rid, record in after.items():
        assert {k: record[k] for k in SDF_KEYS} == {k: uninterrupted[rid][k] for k in SDF_KEYS}


def test_corrupt_record_is_named_in_one_line(tmp_path, capsys):
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.experiment.records import run_id

    # the paper table's headline run of seed 0 (its id, without planning the whole table)
    rid = run_id(compose_run(["experiment=headline", "seed=0", f"results_dir={tmp_path}"])[1])
    path = tmp_path / "runs" / rid / "record.json"
    path.parent.mkdir(parents=True)
    path.write_text(f'{{"run_id": "{rid}", "status": "do')
    from mu2e_ablate.cli import main  # in this process, as the console script calls it

    assert main(["table", f"results_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_failing_job_is_recorded_the_sweep_goes_on_and_exits_nonzero(tiny_sweep, tmp_path, capfd):
    """In this process (``cli.main``, the exit code the console script exits with)."""
    from mu2e_ablate.cli import main

    tuned_pid(tiny_sweep, tmp_path)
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
        SERIAL,
    ]
    capfd.readouterr()
    assert main(args) == 1
    err = capfd.readouterr().err
    records = [json.loads(p.read_text()) for p in tmp_path.glob("runs/*/record.json")]
    records = [r for r in records if r["algo"] == "ppo"]  # not the ceiling the sweep trained first
    assert sorted(r["status"] for r in records) == ["done", "failed"]
    failed = next(r for r in records if r["status"] == "failed")
    assert failed["run_id"] in err and failed["error"]
    assert main(args) == 1  # a rerun retries the failed run only
    assert "1 done (0 trained, 1 skipped), 1 failed" in capfd.readouterr().out


@pytest.mark.slow
def test_submitit_local_launcher_runs_a_small_sweep(tiny_sweep, tmp_path):
    # one seed: one job, a process of its own, that trains the row's ceiling (no other run
    # needs it) and then the row
    tuned_pid(tiny_sweep, tmp_path)
    proc = cli(
        "-m",
        "experiment=headline",
        "seed=0",
        "hydra/launcher=submitit_local",
        f"results_dir={tmp_path}",
        *TINY,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = sorted(r["config"]["row"] for r in done_records(tmp_path))
    assert rows == ["ceiling", "headline"]  # the ceiling too, in the launcher's job


def test_the_paper_tables_shared_ceilings_are_one_launch_and_its_rows_train_their_own(tmp_path):
    """``sweep paper_table seed=0,1`` planned, not trained (the tiny sweep trains 4 of its
    rows): its 17 rows in order, 40 runs; the ceilings it launches first (those RL runs
    share) and the rows' launch, led by the rows whose jobs train their own ceiling."""
    from mu2e_ablate.experiment.ceilings import (
        ceiling_config,
        ceiling_launches,
        merge_experiments,
        own_ceilings,
        own_ceilings_first,
    )
    from mu2e_ablate.experiment.named_sweeps import named_sweep, sweep_args
    from mu2e_ablate.experiment.planning import plan_sweep
    from mu2e_ablate.experiment.records import run_id
    from mu2e_ablate.experiment.requests import table_request

    spec = named_sweep("paper_table")
    args = sweep_args(spec, ["seed=0,1", f"results_dir={tmp_path}"])
    plan = plan_sweep(args)
    request = table_request(
        plan.overrides, plan.runs, "paper_table", spec["reference"], spec["paper_rows"]
    )
    assert [row.label for row in request.rows] == ROWS
    assert all(row.seeds == (0, 1) for row in request.rows)
    assert request.reference == "headline" and request.paper_rows == len(PAPER_ROWS)
    runs = {run_id(r): r for r in plan.runs}
    ceiling_ids = {run_id(ceiling_config(r)) for r in plan.runs if r.algo.name != "bptt"}
    assert len(runs) == 2 * len(ROWS) and len(set(runs) | ceiling_ids) == TOTAL

    def ceilings_of(label: str) -> list[str]:
        return [run_id(ceiling_config(runs[rid])) for rid in request.row(label).run_ids]

    # An RL row's ceiling is the BPTT row of its actor: another run of the sweep; rows that
    # share an actor structure share one ceiling
    for rl, bptt in (("headline", "bptt_headline"), ("resonator", "bptt_resonator")):
        assert ceilings_of(rl) == list(request.row(bptt).run_ids)
    for label in ("ema01", "sum", "sac"):
        assert ceilings_of(label) == ceilings_of("headline")
    # One launch first: the bptt rows, the ceilings that RL rows share. The other structures'
    # ceilings (nn's MLP, no_act's, cd_over1's) each serve one run, whose job trains it
    (launch,) = ceiling_launches(plan)
    assert launch[0] == "experiment=bptt_headline,bptt_resonator" and "seed=0,1" in launch
    own = own_ceilings(plan)
    assert sorted(plan.runs[i].row for i in own.values()) == sorted(
        ["nn", "no_act", "cd_over1"] * 2
    )
    assert all(run_id(ceiling_config(plan.runs[i])) == c for c, i in own.items())
    launched_runs = plan_sweep(launch).runs
    launched = [run_id(r) for r in launched_runs]
    # each ceiling once: by the launch or by its one run, never both, never twice
    assert len(set(launched)) == len(launched) and not set(launched) & set(own)
    assert (
        set(launched) | set(own)
        == {run_id(r) for r in plan.runs if r.algo.name == "bptt"} | ceiling_ids
    )
    assert all(r.algo.name == "bptt" for r in launched_runs)
    # the rows' launch: the same runs, those three rows first (the MLP's, minutes long, at once)
    rows = own_ceilings_first(plan, args)
    swept = next(a for a in rows if a.startswith("experiment="))
    assert swept.split("=")[1].split(",")[:3] == ["nn", "no_act", "cd_over1"]
    assert sorted(run_id(r) for r in plan_sweep(rows).runs) == sorted(runs)
    # a sweep that is no plain comma list keeps Hydra's order
    chosen = [
        f"experiment=choice({','.join(spec['experiments'])})" if a == swept else a for a in rows
    ]
    assert own_ceilings_first(plan, chosen) == chosen
    # once those ceilings are done, the launch is the sweep's own
    for i in own.values():
        ceiling = ceiling_config(plan.runs[i])
        fake_record(tmp_path, run_id(ceiling), ceiling.seed)
    assert own_ceilings_first(plan, args) == list(args)
    # launches that differ in more than the experiment stay apart
    apart = [["experiment=a", "sim=mu2e", "seed=0"], ["experiment=b", "sim=pathological", "seed=0"]]
    assert merge_experiments(apart) == apart
    assert merge_experiments(
        [["experiment=a", "x=1", "seed=0"], ["experiment=b", "x=1", "seed=0"]]
    ) == [["experiment=a,b", "x=1", "seed=0"]]
