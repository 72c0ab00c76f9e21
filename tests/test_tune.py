"""Optuna studies: improve on the starting gains, resume, share one storage, survive kill -9."""

from __future__ import annotations

import datetime
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
import torch
import yaml
from optuna.trial import TrialState

from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.controllers.pid import PidController, PidGains
from mu2e_ablate.studies.optuna import PidObjective, make_storage, study_name, tune

FAST = [
    "tune.target=pid",
    "tune.pid_episodes=2",
    "pid.tune_iterations=3",
    "pid.tune_episodes=1",
    "eval.episodes=4",
]


def gains(tuned: Path, results: Path) -> Path:
    """``results`` given the gradient-tuned PID gains of ``tuned`` (``pid_results``' ``pid/``:
    ``FAST``'s PID budget is ``TINY``'s, one gains file), which every study tunes first as its
    reference: the studies here tune once per ``make test``, not once each."""
    import shutil

    shutil.copytree(tuned / "pid", results / "pid", dirs_exist_ok=True)
    return results


def load(run) -> optuna.Study:
    return optuna.load_study(study_name=study_name(run), storage=make_storage(run))


def states(study: optuna.Study) -> dict[TrialState, int]:
    out: dict[TrialState, int] = {}
    for trial in study.get_trials(deepcopy=False):
        out[trial.state] = out.get(trial.state, 0) + 1
    return out


def test_pid_study_improves_on_the_starting_gains_and_reruns_add_trials(tmp_path, pid_results):
    gains(pid_results, tmp_path)
    _, run = compose_run([f"results_dir={tmp_path}", *FAST, "tune.n_trials=25"])
    result = tune(run)
    objective = PidObjective(run)
    from mu2e_ablate.task.closed_loop import run_closed_loop

    with torch.no_grad():
        start = run_closed_loop(
            objective.loop.model,
            objective.disturbance,
            PidController(PidGains(run.pid.kp, run.pid.ki, run.pid.kd)),
        )
    start_sdf = float(start.sdf(run.sim.fill_bins).mean())
    assert result["tuning_sdf"] > start_sdf + 0.01, (result["tuning_sdf"], start_sdf)
    best = yaml.safe_load((tmp_path / "tune" / "pid" / "best.yaml").read_text())
    assert set(best["gains"]) == {"kp", "ki", "kd"} and best["heldout_sdf"] > 0.6
    for name in ("trials.csv", "history.png", "importances.png"):
        assert (tmp_path / "tune" / "pid" / name).is_file()
    _, again = compose_run([f"results_dir={tmp_path}", *FAST, "tune.n_trials=5"])
    tune(again)
    assert len(load(again).trials) == 30


def params_of(trials) -> list[tuple[tuple[str, float], ...]]:
    return [tuple(sorted(t.params.items())) for t in trials]


def test_a_resumed_study_adds_new_trials_and_stays_reproducible(tmp_path, pid_results):
    # 3 + 3 trials: all within TPE's 10 random start-up trials, which a sampler seeded the
    # same on every invocation would replay.
    studies = []
    for name in ("a", "b"):
        gains(pid_results, tmp_path / name)
        _, run = compose_run([f"results_dir={tmp_path / name}", *FAST, "tune.n_trials=3"])
        tune(run)
        tune(run)
        studies.append(params_of(load(run).trials))
    first, again = studies[0][:3], studies[0][3:]
    assert len(studies[0]) == 6 and len(set(first)) == 3
    assert not set(first) & set(again), "the resumed study replayed its first trials"
    assert studies[1] == studies[0]  # the same study state draws the same new trials


def test_a_storage_password_never_reaches_the_error(tmp_path, capsys):
    from mu2e_ablate.cli import main

    url = "postgresql+psycopg2://alice:SECRETPW@127.0.0.1:1/db"  # nothing listens on port 1
    assert main(["optuna", f"results_dir={tmp_path}", *FAST, f"tune.storage={url}"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "alice:***@127.0.0.1:1/db" in lines[0], captured.err
    assert "SECRETPW" not in captured.err + captured.out


def test_a_password_quoted_by_the_storage_error_is_redacted_too(tmp_path, monkeypatch):
    import mu2e_ablate.studies.optuna as studies
    from mu2e_ablate.errors import StudyError

    url = "postgresql+psycopg2://alice:SECRETPW@127.0.0.1:1/db"
    _, run = compose_run([f"results_dir={tmp_path}", *FAST, f"tune.storage={url}"])

    def quoting(run):  # as a driver whose message names the URL it could not reach
        raise RuntimeError(f"could not connect to {run.tune.storage}")

    monkeypatch.setattr(studies, "make_storage", quoting)
    with pytest.raises(StudyError) as err:
        studies.open_study(run, optuna.pruners.NopPruner())
    assert "SECRETPW" not in str(err.value)
    assert "could not connect to postgresql+psycopg2://alice:***@127.0.0.1:1/db" in str(err.value)


def test_best_pid_file_is_usable_by_runs(tmp_path, pid_results):
    gains(pid_results, tmp_path)
    _, run = compose_run([f"results_dir={tmp_path}", *FAST, "tune.n_trials=3"])
    tune(run)
    from mu2e_ablate.controllers.gains import tuned_gains

    _, user = compose_run([f"results_dir={tmp_path}", "pid=optuna"])
    best = yaml.safe_load((tmp_path / "tune" / "pid" / "best.yaml").read_text())["gains"]
    assert tuned_gains(user, show_progress=False) == PidGains(**best)


def worker(tmp_path: Path, *extra: str) -> subprocess.Popen:
    args = [
        sys.executable,
        "-m",
        "mu2e_ablate",
        "optuna",
        f"results_dir={tmp_path}",
        *FAST,
        *extra,
    ]
    return subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["sqlite", "postgresql"])
def test_two_workers_on_one_storage_finish_n_trials_without_duplicates(
    tmp_path, engine, request, pid_results
):
    gains(pid_results, tmp_path)
    storage = (
        [] if engine == "sqlite" else [f"tune.storage={request.getfixturevalue('postgres_url')}"]
    )
    _, run = compose_run([f"results_dir={tmp_path}", *FAST, *storage])
    tune(
        compose_run([f"results_dir={tmp_path}", *FAST, *storage, "tune.n_trials=1"])[1]
    )  # create study, tune gradient PID
    n = 24
    procs = [
        worker(
            tmp_path,
            *storage,
            f"tune.n_trials={n}",
            f"tune.total_trials={n}",
            f"tune.sampler_seed={i}",
        )
        for i in (1, 2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
    study = load(run)
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    # Each worker stops once N trials are complete; the other may be finishing one more.
    assert n <= len(complete) <= n + 1
    assert len({t.number for t in study.trials}) == len(study.trials)
    assert states(study).get(TrialState.RUNNING, 0) == 0


@pytest.fixture(scope="module")
def postgres_url():
    from engines import postgres_server

    with postgres_server() as url:
        yield url


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["sqlite", "postgresql"])
def test_kill_9_of_a_worker_leaves_a_failed_or_retried_trial_and_the_study_reaches_n(
    tmp_path, engine, request, pid_results
):
    gains(pid_results, tmp_path)
    # Trials of ~1 s (7,200 spills): long enough that the killed one has surely recorded a heartbeat
    # (Optuna never marks stale a trial killed before its first beat: it would stay RUNNING).
    slow = ["tune.pid_episodes=800", "tune.heartbeat_s=1"]
    if engine == "postgresql":  # a real server, shared by the two workers over loopback
        slow.append(f"tune.storage={request.getfixturevalue('postgres_url')}")
    _, run = compose_run([f"results_dir={tmp_path}", *FAST, *slow])
    tune(compose_run([f"results_dir={tmp_path}", *FAST, *slow, "tune.n_trials=1"])[1])
    study = load(run)
    first = worker(tmp_path, *slow, "tune.n_trials=100")

    def mid_trial() -> bool:  # a trial complete and the next (or later) running for 0.3 s
        if first.poll() is not None:
            pytest.fail(
                f"the first worker ended before it was killed: {first.stderr.read()[-2000:]}"
            )
        trials = study.get_trials(deepcopy=False)
        complete = sum(1 for tr in trials if tr.state == TrialState.COMPLETE)
        now = datetime.datetime.now()
        return complete >= 1 and any(
            tr.state == TrialState.RUNNING
            and tr.datetime_start is not None
            and (now - tr.datetime_start).total_seconds() > 0.3
            for tr in trials
        )

    wait_until(mid_trial, "the first worker to be 0.3 s into a trial after a complete one")
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    killed = [t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))]
    assert len(killed) == 1, killed  # the one worker's trial, left RUNNING by the kill
    # A trial is stale once its heartbeat is older than the grace period (3 heartbeats):
    # a lower bound, so a loaded machine only makes it staler.
    time.sleep(4.0)
    # The second worker's first trial is the queued retry of the killed one; one new trial
    # after it shows the study goes on
    n = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))) + 2
    second = worker(tmp_path, *slow, f"tune.n_trials={n + 5}", f"tune.total_trials={n}")
    _, err = second.communicate(timeout=600)
    assert second.returncode == 0, err[-2000:]
    study = load(run)
    counts = states(study)
    assert counts.get(TrialState.COMPLETE, 0) >= n
    assert counts.get(TrialState.RUNNING, 0) == 0  # the killed worker's trial did not stay running
    by_number = {t.number: t for t in study.trials}
    assert by_number[killed[0]].state == TrialState.FAIL  # marked failed by the heartbeat
    retries = [t for t in study.trials if t.system_attrs.get("failed_trial") == killed[0]]
    assert retries, "the killed trial was not queued again"
    assert retries[0].params == by_number[killed[0]].params
    assert retries[0].state == TrialState.COMPLETE  # and the second worker ran the retry


def wait_until(condition, what: str, ceiling_s: float = 600.0) -> None:
    """Poll ``condition`` until it holds; fail the test (not go on) if it never does."""
    deadline = time.monotonic() + ceiling_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up after {ceiling_s:.0f} s waiting for {what}")
        time.sleep(0.1)  # each poll queries the storage; a slow trial runs ~1 s


def test_bad_tune_input_is_one_line(tmp_path, capsys):
    """In this process (``cli.main``, as the console script calls it; a bad override through a
    real process, its exit status and stderr, is test_cli's)."""
    from mu2e_ablate.cli import main

    code = main(["optuna", "target=pidd", f"results_dir={tmp_path}/r"])
    err = capsys.readouterr().err
    assert code == 2 and "tune.target" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_agent_study_trains_over_two_seeds_with_pruning_and_writes_usable_overrides(
    tmp_path, pid_results
):
    from budgets import TINY

    gains(pid_results, tmp_path)  # the tiny runs' tuned PID gains

    base = ["experiment=headline", f"results_dir={tmp_path}", *TINY]
    # Hyperband with max_resource = reports = 2 (below its reduction factor 3) is one
    # successive-halving bracket whose rung at step 1 passes a trial only if it is at least
    # as good there as every earlier trial: of 4 trials, only a strictly rising sequence
    # escapes pruning. With these seeds (TPE and training are seeded), trials 1-3 are pruned.
    _, run = compose_run(
        [
            *base,
            "tune.target=agent",
            "tune.n_trials=4",
            "tune.reports=2",
            "tune.seeds=[0,1]",
            "tune.pruner=hyperband",
        ]
    )
    result = tune(run, base)
    study = optuna.load_study(study_name=study_name(run), storage=make_storage(run))
    assert len(study.trials) == 4
    assert {t.state for t in study.trials} <= {TrialState.COMPLETE, TrialState.PRUNED}
    assert all(len(t.intermediate_values) >= 1 for t in study.trials)
    pruned = [t for t in study.trials if t.state == TrialState.PRUNED]
    assert pruned, "no trial was pruned"
    for trial in pruned:  # each was pruned by the rule above, at the step it last reported
        step = max(trial.intermediate_values)
        earlier = [t.intermediate_values[step] for t in study.trials[: trial.number]]
        assert step == 1 and trial.intermediate_values[step] < max(earlier)
    assert result["value"] == study.best_value  # the best complete trial, not a pruned one
    assert 0 < result["value"] <= 1
    _, tuned = compose_run([*base, *result["overrides"]])  # the overrides compose into a valid run
    assert tuned.algo.learning_rate == pytest.approx(result["params"]["learning_rate"])
