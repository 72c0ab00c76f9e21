"""Optuna search over the PID gains or the RL hyperparameters: ``mu2e-ablate optuna``.

``target=pid``: K_P, K_I, K_D maximising the mean SDF of closed-loop tuning spills
(``Purpose.TUNE``, ``tune.pid_episodes`` per setting seed of ``eval.setting_seeds``); the
best gains are then scored on the held-out spills, beside the gradient-tuned ones.

``target=agent``: learning rate and the few settings that matter (PPO: rollout length,
minibatch size, entropy coefficient; SAC: minibatch size, tau), each trial training on
every seed of ``tune.seeds``; its value is their mean curve SDF, reported
``tune.reports`` times so the median or Hyperband pruner can stop a poor trial early.

Each trial's config is composed from the same Hydra groups as a run. The study lives in
``tune.storage`` (default: SQLite under ``<results_dir>/tune/<target>/``); rerunning the
same command adds ``tune.n_trials`` new trials to it (the sampler's seed is drawn from
``tune.sampler_seed`` and the study's trial count, so a rerun does not replay the first
run's parameters). On RDB storages a heartbeat marks a trial whose worker died as failed
and the retry callback queues it again, so several workers (``tune.total_trials=N`` on
each) finish N trials between them. A password in ``tune.storage`` is shown as ``***``.

Outputs under ``<results_dir>/tune/<target>/``: ``best.yaml`` (for runs: ``pid=optuna``
reads the PID one; the agent one lists the overrides to add), ``trials.csv``,
``history.png`` and ``importances.png``.
"""

from __future__ import annotations

import inspect
import math
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import torch
import yaml
from optuna.storages import JournalStorage, RDBStorage, RetryFailedTrialCallback
from optuna.storages.journal import JournalFileBackend
from optuna.study import MaxTrialsCallback
from optuna.trial import TrialState

from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.errors import StudyError
from mu2e_ablate.experiment.records import identity_payload
from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.provenance import stable_hash, utc_now, versions
from mu2e_ablate.util.redact import redact, url_password

PID_SPACE = {"kp": (-0.02, 0.02), "ki": (0.0, 0.04), "kd": (-0.01, 0.05)}
"""Search box of the PID gains (units of ``PidGains``); the gradient optimum lies inside."""


def tune_dir(run: RunConfig) -> Path:
    return Path(run.results_dir) / "tune" / run.tune.target


def make_storage(run: RunConfig) -> optuna.storages.BaseStorage:
    """The study's storage; RDB storages get a heartbeat and retry of stale trials."""
    url = run.tune.storage
    if url.startswith("journal:"):
        path = Path(url.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return JournalStorage(JournalFileBackend(str(path)))
    if not url:
        directory = tune_dir(run)
        directory.mkdir(parents=True, exist_ok=True)
        url = f"sqlite:///{directory / 'study.db'}"
    # Optuna renamed the retry hook (failed_trial_callback -> heartbeat_stale_trial_callback)
    # and its callback class (RetryFailedTrialCallback -> RetryHeartbeatStaleTrialCallback).
    params = inspect.signature(RDBStorage.__init__).parameters
    hook = (
        "heartbeat_stale_trial_callback"
        if "heartbeat_stale_trial_callback" in params
        else "failed_trial_callback"
    )
    retry_class: Any = getattr(
        optuna.storages, "RetryHeartbeatStaleTrialCallback", RetryFailedTrialCallback
    )
    with warnings.catch_warnings():  # the heartbeat is marked experimental; it is what we need
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        retry: dict[str, Any] = {hook: retry_class(max_retry=3)}
        return RDBStorage(
            url,
            engine_kwargs={"connect_args": {"timeout": 60}} if url.startswith("sqlite") else None,
            heartbeat_interval=run.tune.heartbeat_s,
            grace_period=3 * run.tune.heartbeat_s,
            **retry,
        )


def study_name(run: RunConfig) -> str:
    """The study of a target and base config (the experiment is part of ``run``)."""
    if run.tune.study_name:
        return run.tune.study_name
    payload = identity_payload(run)
    payload.pop("seed")
    if run.tune.target == "pid":  # only the simulator and the scored spills matter
        payload = {
            "sim": payload["sim"],
            "eval": payload["eval"],
            "pid_episodes": run.tune.pid_episodes,
        }
    else:
        payload["tune_seeds"] = list(run.tune.seeds)
    return f"{run.tune.target}-{stable_hash(payload, 10)}"


# ---------------------------------------------------------------- PID target


class PidObjective:
    """Mean tuning-spill SDF of a PID with the trial's gains (the compiled closed loop of
    ``task.linear_loop``, no gradients: far cheaper than the torch loop)."""

    def __init__(self, run: RunConfig) -> None:
        from mu2e_ablate.controllers.tuning import PID_FEATURES
        from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
        from mu2e_ablate.sim.seeding import Purpose
        from mu2e_ablate.task.linear_loop import LinearLoop

        self.run = run
        self.loop = LinearLoop(ReducedSpillModel(run.sim), PID_FEATURES)
        episodes = [
            Episode(s, Purpose.TUNE, i)
            for s in run.eval.setting_seeds
            for i in range(run.tune.pid_episodes)
        ]
        self.disturbance = draw_disturbance(run.sim, episodes)

    def __call__(self, trial: optuna.Trial) -> float:
        from mu2e_ablate.controllers.pid import PidGains
        from mu2e_ablate.controllers.tuning import pid_mean_sdf

        gains = PidGains(*(trial.suggest_float(k, lo, hi) for k, (lo, hi) in PID_SPACE.items()))
        with torch.no_grad():
            try:
                value = pid_mean_sdf(self.loop, self.disturbance, gains.as_tensor())
            except FloatingPointError:
                return math.nan  # Optuna fails the trial and goes on
        return float(value)


def finish_pid(run: RunConfig, study: optuna.Study) -> dict[str, Any]:
    from mu2e_ablate.controllers.gains import sim_hash, tuned_gains, write_gains
    from mu2e_ablate.controllers.pid import PidController, PidGains
    from mu2e_ablate.task.evaluate import heldout_sdfs

    best = PidGains(**{k: float(study.best_params[k]) for k in PID_SPACE})
    seeds, n = run.eval.setting_seeds, run.eval.episodes
    gradient = tuned_gains(run, show_progress=False)
    scores = heldout_sdfs(
        run.sim, seeds, n, {"optuna": PidController(best), "gradient": PidController(gradient)}
    )
    optuna_heldout, gradient_heldout = (
        float(scores["optuna"].mean()),
        float(scores["gradient"].mean()),
    )
    meta = {
        "method": "optuna",
        "study": study.study_name,
        "tuning_sdf": float(study.best_value),
        "heldout_sdf": optuna_heldout,
        "gradient_gains": asdict(gradient),
        "gradient_heldout_sdf": gradient_heldout,
        "complete_trials": len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))),
        "sim_hash": sim_hash(run.sim),
        "sim": asdict(run.sim),
        "versions": versions(),
        "created": utc_now(),
    }
    write_gains(tune_dir(run) / "best.yaml", best, meta)
    return {"best": asdict(best), **meta}


# ---------------------------------------------------------------- agent target


def agent_search_space(run: RunConfig) -> Callable[[optuna.Trial, RunConfig], list[str]]:
    """The search space of the run's algorithm (``agents.algorithms``), as config overrides.

    Raises:
        StudyError: the algorithm has none (BPTT: its budget is its setting); the message
            names those that have one.
    """
    from mu2e_ablate.agents.algorithms import REGISTRY, algorithm

    space = algorithm(run.algo.name).search_space
    if space is None:
        searchable = ", ".join(n for n, e in REGISTRY.items() if e.search_space is not None)
        raise StudyError(
            f"target=agent cannot tune algo={run.algo.name}: accepted an algo with a search space "
            f"({searchable})"
        )
    return space


def agent_overrides(trial: optuna.Trial, run: RunConfig) -> list[str]:
    """The trial's hyperparameters as config overrides (``agent_search_space``)."""
    return agent_search_space(run)(trial, run)


class AgentObjective:
    """Mean curve SDF over ``tune.seeds`` of agents trained with the trial's settings."""

    def __init__(self, base_overrides: Sequence[str], run: RunConfig) -> None:
        self.base = list(base_overrides)
        self.run = run

    def __call__(self, trial: optuna.Trial) -> float:
        from mu2e_ablate.agents.training import start_training
        from mu2e_ablate.config.compose import compose_run
        from mu2e_ablate.controllers.gains import tuned_gains

        overrides = agent_overrides(trial, self.run)
        trial.set_user_attr("overrides", overrides)
        # The same training as a run's (env, episode reuse, actor warm-up), learned in chunks.
        sessions = []
        for seed in self.run.tune.seeds:
            cfg = compose_run([*self.base, *overrides, f"seed={seed}"])[1]
            sessions.append(start_training(cfg, tuned_gains(cfg, show_progress=False)))
        chunk = max(1, self.run.train.timesteps // self.run.tune.reports)
        value = math.nan
        for step in range(self.run.tune.reports):
            scores = []
            for session in sessions:
                session.learn(chunk)
                scores.append(session.curve.score())
            value = sum(scores) / len(scores)
            if not math.isfinite(value):
                return math.nan
            trial.report(value, step)
            if trial.should_prune():
                raise optuna.TrialPruned()
        return value


def finish_agent(run: RunConfig, study: optuna.Study) -> dict[str, Any]:
    best = study.best_trial
    data = {
        "method": "optuna",
        "study": study.study_name,
        "value": float(best.value if best.value is not None else math.nan),
        "params": best.params,
        "overrides": best.user_attrs.get("overrides", []),
        "usage": "python -m mu2e_ablate <the same experiment> "
        + " ".join(best.user_attrs.get("overrides", [])),
        "complete_trials": len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))),
        "versions": versions(),
        "created": utc_now(),
    }
    write_text_atomic(tune_dir(run) / "best.yaml", yaml.safe_dump(data, sort_keys=False))
    return data


# ---------------------------------------------------------------- study


def write_study_outputs(run: RunConfig, study: optuna.Study) -> None:
    """trials.csv and the history / importance plots (matplotlib)."""
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as ovm

    directory = tune_dir(run)
    write_text_atomic(directory / "trials.csv", study.trials_dataframe().to_csv(index=False))
    plots: dict[str, Any] = {
        "history": ovm.plot_optimization_history,
        "importances": ovm.plot_param_importances,
    }
    for name, plot in plots.items():
        try:
            with warnings.catch_warnings():  # optuna marks its matplotlib plots experimental
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                ax = plot(study)
        except (ValueError, RuntimeError) as err:  # importances need >= 2 complete trials
            print(f"tune: no {name} plot ({err})", file=sys.stderr)
            continue
        fig = ax.figure if hasattr(ax, "figure") else ax[0].figure
        fig.set_size_inches(7, 4.2)
        fig.tight_layout()
        fig.savefig(directory / f"{name}.png", dpi=120)
        plt.close(fig)


def sampler_seed(base: int, trials_so_far: int) -> int:
    """Seed of the TPE sampler of an invocation that finds ``trials_so_far`` trials in the
    study: ``base`` for a new study, else one drawn from (base, trials_so_far). A rerun thus
    samples new parameters (with the base seed again it would replay the first run's
    random start-up trials), and stays reproducible for a given study state."""
    if trials_so_far == 0:
        return base
    return int(np.random.SeedSequence([base, trials_so_far]).generate_state(1)[0])


def check_storage_url(url: str) -> None:
    """Refuse an RDB URL whose password holds an ``@`` not percent-encoded.

    SQLAlchemy and libpq both end a URL's password at its first ``@`` and read the rest as
    the host: ``alice:p@ss@db`` would try host ``ss@db``, and the driver's error (``failed to
    resolve host 'ss@db'``) would show the password's tail, which no pattern can tell from a
    host name. ``redact`` masks up to the last ``@``, so the message shows none of it.

    Raises:
        StudyError: one line, the URL masked, saying how to write the password.
    """
    # Before the query: an '@' there (?application_name=a@b) is no part of the password.
    password = url_password(url.split("?", 1)[0])
    if password is not None and "@" in password:
        raise StudyError(
            f"tune.storage={redact(url)} has an '@' inside its password (a URL's password "
            "ends at its first '@', the rest would be read as the host): accepted the "
            "password percent-encoded: @ as %40, : as %3A, / as %2F, ? as %3F, # as %23, % as %25"
        )


def open_study(run: RunConfig, pruner: optuna.pruners.BasePruner) -> optuna.Study:
    """Create or load the study, its sampler seeded by ``sampler_seed``; an unreachable,
    unwritable or corrupt storage raises ``StudyError`` with one line naming it (a
    password in the storage URL or the error shown as ``***``)."""
    check_storage_url(run.tune.storage)
    where = redact(run.tune.storage or f"sqlite:///{tune_dir(run) / 'study.db'}")
    try:
        study = optuna.create_study(
            storage=make_storage(run),
            study_name=study_name(run),
            direction="maximize",
            pruner=pruner,
            load_if_exists=True,
        )
        trials_so_far = len(study.get_trials(deepcopy=False))
    except Exception as err:  # sqlalchemy, a missing DB driver, OSError, a corrupt file, ...
        # Redacted before it is cut short: a cut could drop the '@' that ends a password.
        first = redact((str(err).strip().splitlines() or [type(err).__name__])[0])[:300]
        raise StudyError(
            f"tune.storage={where} cannot be opened ({type(err).__name__}: {first}); accepted a reachable "
            "RDB URL (dialect://user@host/db, its driver installed), journal:<writable path>, or empty (SQLite)"
        ) from None
    study.sampler = optuna.samplers.TPESampler(
        seed=sampler_seed(run.tune.sampler_seed, trials_so_far)
    )
    return study


def tune(run: RunConfig, base_overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Add ``tune.n_trials`` trials to the study, then write its outputs; returns best.yaml's content."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    t = run.tune
    pruner: optuna.pruners.BasePruner = {
        "median": optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=1),
        "hyperband": optuna.pruners.HyperbandPruner(min_resource=1, max_resource=t.reports),
        "none": optuna.pruners.NopPruner(),
    }[t.pruner if t.target == "agent" else "none"]
    if t.target == "agent":
        agent_search_space(run)  # an algo without one: one line, before any study is made
    study = open_study(run, pruner)  # first: a bad storage costs one line, not a tuned PID
    if t.target == "pid":
        from mu2e_ablate.controllers.gains import tuned_gains

        tuned_gains(run)  # the gradient-tuned reference, before the study
        objective: Any = PidObjective(run)
    else:
        objective = AgentObjective(base_overrides, run)
    callbacks = []
    if t.total_trials > 0:
        callbacks.append(MaxTrialsCallback(t.total_trials, states=(TrialState.COMPLETE,)))
        done = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
        if done >= t.total_trials:
            print(f"tune: study {study.study_name} already has {done} complete trials")
    study.optimize(
        objective,
        n_trials=t.n_trials,
        callbacks=callbacks,
        catch=(FloatingPointError,),
        show_progress_bar=sys.stderr.isatty(),
    )
    result = finish_pid(run, study) if t.target == "pid" else finish_agent(run, study)
    write_study_outputs(run, study)
    return result


def optuna_command(run: RunConfig, base_overrides: Sequence[str]) -> int:
    """``mu2e-ablate optuna target=pid|agent [overrides]``: add trials, write the outputs."""
    result = tune(run, base_overrides)
    directory = tune_dir(run)
    if run.tune.target == "pid":
        b = result["best"]
        print(
            f"optuna pid: {result['complete_trials']} complete trials; best K_P={b['kp']:.5g} K_I={b['ki']:.5g} "
            f"K_D={b['kd']:.5g}: tuning SDF {result['tuning_sdf']:.4f}, held-out SDF {result['heldout_sdf']:.4f} "
            f"(gradient-tuned {result['gradient_heldout_sdf']:.4f}); wrote {directory}"
        )
    else:
        print(
            f"optuna agent: {result['complete_trials']} complete trials; best mean curve SDF {result['value']:.4f} "
            f"with {' '.join(result['overrides'])}; wrote {directory}"
        )
    return 0


__all__ = ["optuna_command", "tune"]
