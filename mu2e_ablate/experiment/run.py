"""One run: train the agent of a config on setting ``seed``, evaluate it against the tuned
PID and the unregulated spill on the same held-out spills, write the record.

A run whose ``run_id`` already has a ``done`` record of the current code is not repeated:
its record is returned as it is. A stale one (made by other code) is trained again, with
one line saying so, unless ``reuse_records=true``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import traceback
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import yaml

from mu2e_ablate.agents.algorithms import algorithm
from mu2e_ablate.agents.bptt import train_bptt
from mu2e_ablate.agents.controller import PolicyController
from mu2e_ablate.agents.training import curve_episodes, train_agent
from mu2e_ablate.config.algo_schema import DEFAULT_BACKEND, default_backend_dropped
from mu2e_ablate.config.schema import BpttConfig, RunConfig, SimConfig
from mu2e_ablate.controllers.gains import tuned_gains, tuned_pidr
from mu2e_ablate.controllers.linear import LinearController
from mu2e_ablate.controllers.pid import PidController, PidGains
from mu2e_ablate.errors import RunFailed
from mu2e_ablate.experiment.ceilings import ceiling_config, ceiling_run_id
from mu2e_ablate.experiment.locks import RunLock
from mu2e_ablate.experiment.records import (
    RECORD_SCHEMA_VERSION,
    done_record,
    group_id,
    record_state,
    run_dir,
    run_id,
    stale_note,
    write_record,
)
from mu2e_ablate.task.closed_loop import Controller, unregulated
from mu2e_ablate.task.evaluate import heldout_sdf, heldout_sdfs, simulate
from mu2e_ablate.task.features import resonator_bank
from mu2e_ablate.task.metrics import headroom_captured, vs_noise, vs_pid
from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.provenance import code_fingerprint, provenance, utc_now, versions
from mu2e_ablate.util.redact import redact, redact_tree


def _identity(cfg: RunConfig) -> dict[str, Any]:
    bptt = isinstance(cfg.algo, BpttConfig)
    return {
        "run_id": run_id(cfg),
        "schema_version": RECORD_SCHEMA_VERSION,
        "code_fingerprint": code_fingerprint(),
        "seed": cfg.seed,
        "policy": cfg.policy.kind,
        "policy_init": getattr(cfg.policy, "init", None),
        "reward": None if bptt else cfg.reward.kind,
        "alpha": None if bptt else getattr(cfg.reward, "alpha", None),
        "algo": cfg.algo.name,
        # named only when not the default (sb3), so an sb3 record is as before the key
        **({"backend": backend(cfg)} if backend(cfg) != DEFAULT_BACKEND else {}),
        "state": cfg.state.name,
        "features": list(cfg.state.features),
        "sim": cfg.sim.name,
        "group_id": group_id(cfg),
        "config": saved_config(cfg),
    }


def backend(cfg: RunConfig) -> str:
    """The run's ``algo.backend`` (``sb3`` for an algorithm without the key: ARS, BPTT)."""
    return str(getattr(cfg.algo, "backend", DEFAULT_BACKEND))


def run_versions(cfg: RunConfig) -> dict[str, str]:
    """The versions behind a run's numbers: ``util.provenance.versions`` and, for
    ``algo.backend=sbx``, those of jax, flax and sbx-rl (the registry's implementation)."""
    extra = algorithm(cfg.algo.name).implementation(backend(cfg)).versions()
    return {**versions(), **extra}


def saved_config(cfg: RunConfig) -> dict[str, Any]:
    """The resolved config as a record and ``config.yaml`` keep it: storage passwords as
    ``***``, ``algo.backend`` only when not the default ``sb3`` (records as before the key)."""
    config = asdict(cfg)
    config["algo"] = default_backend_dropped(config["algo"])
    return redact_tree(config)


def evaluation_sim(cfg: RunConfig) -> SimConfig:
    """The simulator a run's held-out spills are scored on: its own, or ``eval.backend``'s."""
    return cfg.sim if cfg.eval.backend == "sim" else replace(cfg.sim, backend=cfg.eval.backend)


BASELINE_CACHE_SIZE = 256
"""Entries of ``baseline_scores``' memo: a sweep's settings times its PID tunings, and more."""
_baselines: dict[str, dict[str, float]] = {}


def baseline_scores(
    cfg: RunConfig, sim: SimConfig, gains: PidGains, pidr: LinearController
) -> dict[str, float]:
    """Mean held-out SDF of the PID, the PID+R and the unregulated spill on the run's
    held-out spills of ``sim``, and the PID's on its learning curve's spills (``curve_pid``,
    the curve's reference level).

    They depend on the simulator, the spills and the baselines' own numbers, not on the
    agent, so a process that runs several rows of one setting (a launcher's worker, a
    sweep run in place) simulates them once: memoised in the process under all of those,
    the same floats as simulating them again (the closed loops are deterministic)."""
    bank, curve = pidr.resonators, curve_episodes(cfg)
    key = json.dumps(
        [
            asdict(sim),
            cfg.seed,
            cfg.eval.episodes,
            asdict(cfg.sim),
            [(e.setting_seed, e.purpose.value, e.index) for e in curve],
            asdict(gains),
            pidr.weights.tolist(),
            pidr.bias.tolist(),
            pidr.feature_names,
            None if bank is None else asdict(bank),
        ],
        sort_keys=True,
    )
    if key not in _baselines:
        controllers: dict[str, Controller] = {
            "pid": PidController(gains),
            "pidr": pidr,
            "noise": unregulated,
        }
        sdfs = heldout_sdfs(sim, [cfg.seed], cfg.eval.episodes, controllers)
        scores = {k: float(v.mean()) for k, v in sdfs.items()}
        scores["curve_pid"] = float(
            simulate(cfg.sim, curve, PidController(gains)).sdf(cfg.sim.fill_bins).mean()
        )
        if len(_baselines) >= BASELINE_CACHE_SIZE:
            _baselines.clear()
        _baselines[key] = scores
    return dict(_baselines[key])


def _curve_csv(points: list[tuple[int, float]]) -> str:
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["timesteps", "eval_sdf"])
    writer.writerows(points)
    return out.getvalue()


def execute(cfg: RunConfig) -> dict[str, Any]:
    """Train and evaluate one run (or return its done record); returns the record.

    An RL run needs its ceiling (the BPTT run of its actor): it is trained first when no
    done record of it exists (a sweep plans ceilings before the RL runs)."""
    state, existing = record_state(cfg, warn=True)
    if state == "done" and existing is not None:
        return {**existing, "skipped": True}
    if state == "stale" and existing is not None:
        print(f"run {existing['run_id']}: trains again: its record was {stale_note(existing)}")
    ceiling = None if isinstance(cfg.algo, BpttConfig) else execute(ceiling_config(cfg))
    directory = run_dir(cfg)
    gains = tuned_gains(cfg, show_progress=cfg.train.progress_bar)
    pidr = tuned_pidr(cfg, show_progress=cfg.train.progress_bar)
    with RunLock(directory) as lock:
        existing = done_record(cfg)  # finished by another process while we waited
        if existing is not None:
            return {**existing, "skipped": True}
        return _train_evaluate_record(cfg, gains, pidr, ceiling, directory, lock.owner_tag)


def _train_evaluate_record(
    cfg: RunConfig,
    gains: PidGains,
    pidr: LinearController,
    ceiling: dict[str, Any] | None,
    directory: Path,
    owner_tag: str,
) -> dict[str, Any]:
    started = utc_now()
    # Named per owner: even two processes that both think they own the run never share it.
    partial_model = directory / f"model.partial.{owner_tag}.zip"
    try:
        write_text_atomic(
            directory / "config.yaml", yaml.safe_dump(saved_config(cfg), sort_keys=False)
        )
        result = (
            train_bptt(cfg, gains)
            if isinstance(cfg.algo, BpttConfig)
            else train_agent(cfg, gains, directory)
        )
        write_text_atomic(directory / "curve.csv", _curve_csv(result.curve))
        result.model.save(partial_model)
        partial_model.replace(directory / "model.zip")
        seeds, n = [cfg.seed], cfg.eval.episodes
        sim = evaluation_sim(cfg)
        agent = PolicyController(
            result.model.policy, cfg.state.features, resonator_bank(cfg.state, cfg.sim)
        )
        scores = {
            "agent": float(heldout_sdf(sim, seeds, n, agent).mean()),
            **baseline_scores(cfg, sim, gains, pidr),
        }
        curve_pid = scores.pop("curve_pid")
        if not all(math.isfinite(v) for v in scores.values()):
            raise FloatingPointError(f"non-finite SDF: {scores}")
        sdf_agent, sdf_pid = scores["agent"], scores["pid"]
        # A BPTT run is its own structure's ceiling.
        sdf_ceiling = sdf_agent if ceiling is None else float(ceiling["sdf_agent"])
        record = {
            **_identity(cfg),
            "status": "done",
            "sdf_agent": sdf_agent,
            "sdf_pid": sdf_pid,
            "sdf_pidr": scores["pidr"],
            "sdf_noise": scores["noise"],
            "sdf_ceiling": sdf_ceiling,
            "ceiling_run_id": ceiling_run_id(cfg, ceiling),
            "vs_pid": vs_pid(sdf_agent, sdf_pid),
            "vs_noise": vs_noise(sdf_agent, scores["noise"]),
            "vs_pidr": vs_pid(sdf_agent, scores["pidr"]),
            "vs_ceiling": vs_pid(sdf_agent, sdf_ceiling),
            "headroom": sdf_ceiling - sdf_pid,
            "headroom_captured": headroom_captured(sdf_agent, sdf_pid, sdf_ceiling),
            "eval_episodes": n,
            "eval_backend": sim.backend,
            "pid_gains": asdict(gains),
            "timesteps": int(result.model.num_timesteps),
            "train_seconds": result.train_seconds,
            "curve_final_sdf": result.curve[-1][1] if result.curve else None,
            "curve_selected_timesteps": result.selected_timesteps,
            "bptt_starts": result.bptt_starts,
            "curve_pid_sdf": curve_pid,
            "provenance": {**provenance(started), "sweep": cfg.sweep_id or None},
            "versions": run_versions(cfg),
            "created": utc_now(),
        }
        write_record(directory, record)
        return record
    except Exception as err:
        failed = {
            **_identity(cfg),
            "status": "failed",
            "error": redact(f"{type(err).__name__}: {err}"),
            "traceback": redact(traceback.format_exc(limit=8)),
            "provenance": provenance(started),
            "versions": run_versions(cfg),
            "created": utc_now(),
        }
        try:
            write_record(directory, failed)
        except OSError:  # the disk is full, say: no record, so the run counts as missing
            pass
        raise RunFailed(redact(f"run {run_id(cfg)} failed: {type(err).__name__}: {err}")) from err
    finally:
        partial_model.unlink(missing_ok=True)


def summary_line(record: dict[str, Any]) -> str:
    alpha = f" alpha={record['alpha']}" if record.get("alpha") is not None else ""
    how = (
        "skipped (done before)"
        if record.get("skipped")
        else f"trained {record['timesteps']:,} steps in {record['train_seconds']:.0f} s"
    )
    return (
        f"run {record['run_id']} seed {record['seed']} [{record['policy']}/{record['reward']}{alpha}/"
        f"{record['algo']}/{record['state']}]: SDF agent {record['sdf_agent']:.4f}, PID {record['sdf_pid']:.4f}, "
        f"noise {record['sdf_noise']:.4f}; vs_pid {record['vs_pid']:+.2f} %, vs_noise {record['vs_noise']:+.1f} %; {how}"
    )


def run(cfg: RunConfig) -> float:
    """The Hydra job: one run, a one-line summary; returns the agent's held-out SDF."""
    record = execute(cfg)
    print(summary_line(record), flush=True)
    return float(record["sdf_agent"])
