"""Performance benchmark: throughput of the simulator and environments.

Writes ``<results_dir>/bench/bench.json`` (through ``util.bench_file``, which merges each
section into the file, so later sections add their own figures) and prints a summary. Speed-ups are ratios measured
in the same run, so a noisy machine shifts both sides alike.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.controllers.pid import PidController, PidGains
from mu2e_ablate.envs import Mu2eSpillEnv, SpillTask
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import run_closed_loop
from mu2e_ablate.task.features import FEATURE_SCALES
from mu2e_ablate.task.linear_loop import LinearLoop
from mu2e_ablate.util.bench_file import bench_path, write_bench

BENCH_GAINS = PidGains(0.0, 0.02, 0.02)


def best_of(repeats: int, work: Callable[[], Any]) -> float:
    """Shortest wall time of ``repeats`` calls [s] (the least disturbed by other load)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return min(times)


def episodes(n: int) -> list[Episode]:
    return [Episode(i % 9, Purpose.BENCH, i) for i in range(n)]


def bench_simulator(run: RunConfig, batch: int, repeats: int) -> dict[str, float]:
    """Closed-loop PID spills of the reduced model: forward, and at B >= 64 forward+backward."""
    model = ReducedSpillModel(run.sim)
    dist = draw_disturbance(run.sim, episodes(batch))
    steps = batch * run.sim.n_steps

    def forward() -> None:
        with torch.no_grad():
            run_closed_loop(model, dist, PidController(BENCH_GAINS))

    out = {"forward_steps_per_s": steps / best_of(repeats, forward)}
    if batch >= 64:

        def forward_backward() -> None:
            gains = BENCH_GAINS.as_tensor(model.dtype).requires_grad_(True)
            run_closed_loop(model, dist, PidController(gains)).sdf(
                run.sim.fill_bins
            ).mean().backward()

        out["forward_backward_steps_per_s"] = steps / best_of(repeats, forward_backward)
        # The same PID as a linear actor in the compiled loop: value and exact gradient.
        loop = LinearLoop(model, ("P", "I", "D"))
        weights = np.array([BENCH_GAINS.kp, BENCH_GAINS.ki * FEATURE_SCALES["I"], BENCH_GAINS.kd])
        loop.sdf_and_gradient(dist, weights, 0.0)  # compile (or load the cached kernel) first
        out["linear_loop_value_and_gradient_steps_per_s"] = steps / best_of(
            repeats, lambda: loop.sdf_and_gradient(dist, weights, 0.0)
        )
        out["speedup_linear_loop_vs_autograd"] = (
            out["linear_loop_value_and_gradient_steps_per_s"] / out["forward_backward_steps_per_s"]
        )
    out["disturbance_draw_s"] = best_of(repeats, lambda: draw_disturbance(run.sim, episodes(batch)))
    return out


def bench_task(run: RunConfig, batch: int, repeats: int, *, compiled: bool = True) -> float:
    """Env-steps/s of the batched task (reset with disturbance draw, features, rewards),
    compiled (the env's path on the reduced model) or through the torch model."""
    task = SpillTask(run.sim, run.state, run.reward, compiled=compiled)
    command = torch.zeros(batch, dtype=task.model.dtype)

    def spill() -> None:
        task.reset(episodes(batch))
        for _ in range(run.sim.n_steps):
            task.step(command)

    return batch * run.sim.n_steps / best_of(repeats, spill)


def bench_gym_env(run: RunConfig, repeats: int) -> float:
    """Env-steps/s of the single gymnasium env (Python overhead included)."""
    env = Mu2eSpillEnv(setting_seed=0, state=list(run.state.features))
    action = np.zeros(1, dtype=np.float32)

    def spill() -> None:
        env.reset(seed=0)
        for _ in range(run.sim.n_steps):
            env.step(action)

    return run.sim.n_steps / best_of(repeats, spill)


def copy_pid_gains(run: RunConfig, results_dir: Path) -> None:
    """Give a scratch results dir the tuned PID gains, so timed work does not include tuning."""
    shutil.copytree(Path(run.results_dir) / "pid", results_dir / "pid", dirs_exist_ok=True)


def bench_training(run: RunConfig, plain_timesteps: int = 4096) -> dict[str, Any]:
    """Training throughput of the headline config vs plain SB3 on the single gymnasium env.

    Ours: PPO with the run's settings on the batched VecEnv (B = ``train.spills``), one
    rollout plus update timed. Plain: ``make_vec_env("Mu2eSpill-v0", n_envs=1)`` with
    SB3's default PPO settings. Both on one torch thread, in this process, one after the other.
    Then one whole headline run at the default budget (train + evaluation) in a temp dir.
    """
    import tempfile

    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from mu2e_ablate.agents.algorithms import build_model, silent_logger
    from mu2e_ablate.agents.training import make_training_env
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.controllers.gains import tuned_gains
    from mu2e_ablate.experiment.run import execute

    _, headline = compose_run(
        ["experiment=headline", f"results_dir={run.results_dir}", "train.progress_bar=false"]
    )
    gains = tuned_gains(headline, show_progress=False)
    env = make_training_env(headline)
    ours_steps = 2 * headline.algo.n_steps * headline.train.spills
    plain_env = make_vec_env("Mu2eSpill-v0", n_envs=1, env_kwargs={"setting_seed": 0})

    def ours_rate() -> float:
        model = build_model(headline, env, gains)
        start = time.perf_counter()
        model.learn(total_timesteps=ours_steps)
        return model.num_timesteps / (time.perf_counter() - start)

    def plain_rate_once() -> float:
        plain = PPO("MlpPolicy", plain_env, seed=0, device="cpu", verbose=0)
        plain.set_logger(silent_logger())
        start = time.perf_counter()
        plain.learn(total_timesteps=plain_timesteps)
        return plain.num_timesteps / (time.perf_counter() - start)

    # Alternate the two and keep each one's best, so a burst of other load hits both alike.
    ours, plain_rate = 0.0, 0.0
    for _ in range(2):
        ours = max(ours, ours_rate())
        plain_rate = max(plain_rate, plain_rate_once())

    with tempfile.TemporaryDirectory() as tmp:
        copy_pid_gains(run, Path(tmp))
        _, timed = compose_run(
            ["experiment=headline", f"results_dir={tmp}", "train.progress_bar=false"]
        )
        start = time.perf_counter()
        record = execute(timed)
        wall = time.perf_counter() - start
    return {
        "headline_batched_env_steps_per_s": ours,
        "plain_sb3_default_ppo_env_steps_per_s": plain_rate,
        "speedup_vs_plain_sb3": ours / plain_rate,
        "headline_run_wall_s": wall,
        "headline_run_timesteps": record["timesteps"],
        "headline_run_sdf_agent": record["sdf_agent"],
        "headline_run_sdf_pid": record["sdf_pid"],
    }


def bench_ars(run: RunConfig, iterations: int = 4) -> dict[str, Any]:
    """ARS on the resonator actor (``experiment=ars_resonator``): env-steps/s of the
    project's batched candidates against sb3-contrib's ARS as it is, which scores its
    candidates one after another through ``evaluate_policy`` on a one-spill VecEnv; the
    same settings and ``iterations`` updates each, PID gains already tuned."""
    from sb3_contrib import ARS

    from mu2e_ablate.agents.algorithms import silent_logger
    from mu2e_ablate.agents.training import start_training
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.controllers.gains import tuned_gains
    from mu2e_ablate.envs import Mu2eSpillVecEnv

    _, ars = compose_run(
        [
            "experiment=ars_resonator",
            f"results_dir={run.results_dir}",
            "train.progress_bar=false",
            "train.curve_every=100000000",  # throughput of the search, not of the curve
        ]
    )
    algo = ars.algo
    steps = iterations * 2 * algo.n_delta * algo.n_eval_episodes * ars.sim.n_steps
    session = start_training(ars, tuned_gains(ars, show_progress=False))
    start = time.perf_counter()
    session.learn(steps)
    batched = steps / (time.perf_counter() - start)
    one_env = Mu2eSpillVecEnv(ars.sim, ars.state, ars.reward, setting_seed=0, num_envs=1)
    plain = ARS(
        "LinearPolicy",
        one_env,
        n_delta=algo.n_delta,
        n_top=algo.n_top,
        learning_rate=algo.learning_rate,
        delta_std=algo.delta_std,
        n_eval_episodes=algo.n_eval_episodes,
        policy_kwargs={"with_bias": True},
        seed=0,
        device="cpu",
    )
    plain.set_logger(silent_logger())
    start = time.perf_counter()
    plain.learn(steps)
    plain_rate = steps / (time.perf_counter() - start)
    return {
        "iterations": iterations,
        "env_steps": steps,
        "batched_ars_env_steps_per_s": batched,
        "plain_sb3_contrib_ars_env_steps_per_s": plain_rate,
        "speedup_batched_ars_vs_plain": batched / plain_rate,
    }


def bench_mlp_gradient(run: RunConfig, repeats: int = 3) -> dict[str, Any]:
    """One Adam step's objective and gradient of the MLP ceiling (``experiment=nn``'s actor
    and its ``train.bptt_spills`` spills): the compiled reverse-mode loop BPTT uses
    (``agents.bptt.actor_objective``) against autograd through the torch loop, in the same
    run; and their gradients' relative difference, which is the gap between the compiled
    loop's float64 physics and the torch loop's ``sim.dtype`` (float32 by default), not an
    error of either (``tests/test_gradient.py`` holds the two to 1e-7 in float64)."""
    from mu2e_ablate.agents.bptt import _container, actor_objective, mean_parameters
    from mu2e_ablate.agents.controller import deterministic_action
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.controllers.tuning import closed_loop_mean_sdf
    from mu2e_ablate.experiment.ceilings import ceiling_config
    from mu2e_ablate.task.features import FeatureState, feature_vector, resonator_bank

    _, nn = compose_run(["experiment=nn", f"results_dir={run.results_dir}"])
    ceiling = ceiling_config(nn)
    policy = _container(ceiling, None).policy
    sim = ReducedSpillModel(ceiling.sim)
    dist = draw_disturbance(ceiling.sim, episodes(ceiling.train.bptt_spills))
    names = list(ceiling.state.features)
    bank = resonator_bank(ceiling.state, ceiling.sim)

    class TorchActor:  # the policy's mean action as a controller of the torch loop
        resonators = bank

        def __call__(self, state: FeatureState) -> torch.Tensor:
            obs = feature_vector(state, names).to(torch.float32)
            return deterministic_action(policy, obs).reshape(-1).to(state.error.dtype)

    params = mean_parameters(policy)
    gradients: dict[str, torch.Tensor] = {}

    def step(objective: Callable[[Any], torch.Tensor], name: str) -> Callable[[], None]:
        def work() -> None:
            for p in params:
                p.grad = None
            objective(dist).backward()
            gradients[name] = torch.cat([p.grad.reshape(-1) for p in params if p.grad is not None])

        return work

    compiled = best_of(repeats, step(actor_objective(policy, sim, names, bank), "compiled"))
    autograd = best_of(repeats, step(closed_loop_mean_sdf(sim, TorchActor), "autograd"))
    difference = (gradients["compiled"] - gradients["autograd"]).norm() / gradients[
        "autograd"
    ].norm()
    return {
        "spills": ceiling.train.bptt_spills,
        "compiled_reverse_mode_step_s": compiled,
        "autograd_torch_loop_step_s": autograd,
        "speedup_compiled_vs_autograd": autograd / compiled,
        "gradient_relative_difference": float(difference),
    }


def bench_tune(run: RunConfig, trials: int = 200, workers: int = 2) -> dict[str, Any]:
    """Wall time of ``trials`` Optuna PID trials shared by ``workers`` processes on one SQLite study."""
    import subprocess
    import sys
    import tempfile

    import optuna

    with tempfile.TemporaryDirectory() as tmp:
        copy_pid_gains(run, Path(tmp))
        args = [
            sys.executable,
            "-m",
            "mu2e_ablate",
            "optuna",
            "target=pid",
            f"results_dir={tmp}",
            f"tune.n_trials={trials}",
            f"tune.total_trials={trials}",
        ]
        start = time.perf_counter()
        # Each worker's stderr is kept, so a worker that fails says why (in bench.json).
        logs = [Path(tmp) / f"worker-{i}.stderr" for i in range(workers)]
        handles = [open(log, "w") for log in logs]
        procs = [
            subprocess.Popen(
                [*args, f"tune.sampler_seed={i}"], stdout=subprocess.DEVNULL, stderr=handle
            )
            for i, handle in enumerate(handles)
        ]
        codes = [p.wait() for p in procs]
        wall = time.perf_counter() - start
        for handle in handles:
            handle.close()
        errors = {i: logs[i].read_text()[-2000:] for i, code in enumerate(codes) if code != 0}
        storage = f"sqlite:///{Path(tmp) / 'tune' / 'pid' / 'study.db'}"
        summaries = optuna.get_all_study_summaries(storage)
        complete = sum(
            1
            for s in summaries
            for t in optuna.load_study(study_name=s.study_name, storage=storage).trials
            if t.state == optuna.trial.TrialState.COMPLETE
        )
    return {
        "pid_trials_wall_s": wall,
        "trials": trials,
        "complete": complete,
        "workers": workers,
        "exit_codes": codes,
        "worker_stderr_of_failed": errors,
    }


def bench_tracking(run: RunConfig, particles: int = 20000) -> dict[str, Any]:
    """Wall time of one unregulated tracked spill with ``particles`` macro-particles, one core."""
    from dataclasses import replace

    from mu2e_ablate.task.closed_loop import unregulated
    from mu2e_ablate.task.evaluate import simulate

    sim = replace(run.sim, backend="tracking", tracking_particles=particles)
    seconds = best_of(2, lambda: simulate(sim, [Episode(0, Purpose.BENCH, 0)], unregulated))
    return {"one_spill_s": seconds, "particles": particles}


def bench_calibrate(run: RunConfig, spills: int = 32) -> dict[str, Any]:
    """Wall time of ``calibrate`` on ``spills`` unregulated spills of the run's preset (32
    spill files of distinct settings, the default fit budget, the fit's judgement against its
    null, its preset and report written in a temp dir); the target is 2 minutes."""
    import os
    import tempfile

    from mu2e_ablate.calibration.forward import unregulated_spills
    from mu2e_ablate.calibration.spill_file import spill_text
    from mu2e_ablate.studies.calibrate import calibrate_command

    rates = unregulated_spills(run.sim, [Episode(i, Purpose.BENCH, 0) for i in range(spills)])
    with tempfile.TemporaryDirectory() as tmp:
        files = []
        for i, rate in enumerate(rates):
            files.append(Path(tmp) / f"spill_{i:03d}.txt")
            files[-1].write_text(spill_text(rate, run.sim.step_ms, ["bench"]))
        (Path(tmp) / "conf").mkdir()
        previous = os.environ.get("MU2E_CONF_DIR")
        os.environ["MU2E_CONF_DIR"] = str(Path(tmp) / "conf")
        try:
            start = time.perf_counter()
            # the judgement included; a fit it would refuse is timed all the same
            args = [*map(str, files), "--name", "bench", f"sim={run.sim.name}", "--accept-poor-fit"]
            calibrate_command([*args, f"results_dir={tmp}"])
            wall = time.perf_counter() - start
        finally:
            if previous is None:
                os.environ.pop("MU2E_CONF_DIR", None)
            else:
                os.environ["MU2E_CONF_DIR"] = previous
    return {"spills": spills, "preset": run.sim.name, "wall_s": wall, "target_s": 120.0}


def run_bench(run: RunConfig) -> dict[str, Any]:
    figures: dict[str, Any] = {
        "simulator": {},
        "task_env_steps_per_s": {},
        "torch_task_env_steps_per_s": {},
        "speedup_compiled_task_vs_torch": {},
    }
    for batch in (1, 64, 1024):
        repeats = 3 if batch < 1024 else 2
        key = f"B={batch}"
        figures["simulator"][key] = bench_simulator(run, batch, repeats)
        figures["task_env_steps_per_s"][key] = bench_task(run, batch, repeats)
        figures["torch_task_env_steps_per_s"][key] = bench_task(run, batch, repeats, compiled=False)
        figures["speedup_compiled_task_vs_torch"][key] = (
            figures["task_env_steps_per_s"][key] / figures["torch_task_env_steps_per_s"][key]
        )
    figures["gym_env_steps_per_s"] = bench_gym_env(run, 3)
    figures["speedup_batched_B1024_vs_gym_env"] = (
        figures["task_env_steps_per_s"]["B=1024"] / figures["gym_env_steps_per_s"]
    )
    path = bench_path(run.results_dir)
    write_bench(path, "simulation", figures)
    for batch in (1, 64, 1024):
        sim = figures["simulator"][f"B={batch}"]
        extra = (
            f", fwd+bwd {sim['forward_backward_steps_per_s']:,.0f}, compiled linear loop with "
            f"gradient {sim['linear_loop_value_and_gradient_steps_per_s']:,.0f} "
            f"({sim['speedup_linear_loop_vs_autograd']:.0f}x)"
            if "forward_backward_steps_per_s" in sim
            else ""
        )
        print(
            f"B={batch:5d}: simulator fwd {sim['forward_steps_per_s']:,.0f} steps/s{extra}; "
            f"task (with resets) {figures['task_env_steps_per_s'][f'B={batch}']:,.0f} env-steps/s, "
            f"{figures['speedup_compiled_task_vs_torch'][f'B={batch}']:.1f}x the torch task"
        )
    print(
        f"gymnasium env (B=1): {figures['gym_env_steps_per_s']:,.0f} env-steps/s; "
        f"batched B=1024 is {figures['speedup_batched_B1024_vs_gym_env']:.0f}x"
    )
    training = bench_training(run)
    write_bench(path, "training", training)
    print(
        f"training (headline PPO): {training['headline_batched_env_steps_per_s']:,.0f} env-steps/s batched vs "
        f"{training['plain_sb3_default_ppo_env_steps_per_s']:,.0f} plain SB3 (n_envs=1, default PPO): "
        f"{training['speedup_vs_plain_sb3']:.1f}x; one headline run at the default budget "
        f"({training['headline_run_timesteps']:,} steps) {training['headline_run_wall_s']:.0f} s"
    )
    ars = bench_ars(run)
    write_bench(path, "ars", ars)
    print(
        f"ARS (resonator actor): {ars['batched_ars_env_steps_per_s']:,.0f} env-steps/s with every "
        f"candidate on one batched env vs {ars['plain_sb3_contrib_ars_env_steps_per_s']:,.0f} for "
        f"sb3-contrib's ARS on one env: {ars['speedup_batched_ars_vs_plain']:.0f}x"
    )
    mlp = bench_mlp_gradient(run)
    write_bench(path, "mlp_gradient", mlp)
    print(
        f"BPTT of the MLP ({mlp['spills']} spills): one objective and gradient in "
        f"{mlp['compiled_reverse_mode_step_s']:.3f} s compiled (reverse mode) vs "
        f"{mlp['autograd_torch_loop_step_s']:.3f} s through autograd: "
        f"{mlp['speedup_compiled_vs_autograd']:.1f}x (gradients {mlp['gradient_relative_difference']:.1e} "
        "apart, relative: float64 physics against the torch loop's sim.dtype)"
    )
    tune = bench_tune(run)
    write_bench(path, "tune", tune)
    print(
        f"optuna: {tune['complete']} PID trials by {tune['workers']} workers on one SQLite study "
        f"in {tune['pid_trials_wall_s']:.1f} s"
    )
    tracking = bench_tracking(run)
    write_bench(path, "tracking", tracking)
    print(
        f"tracking: one spill with {tracking['particles']:,} macro-particles in {tracking['one_spill_s']:.2f} s"
    )
    calibration = bench_calibrate(run)
    write_bench(path, "calibrate", calibration)
    print(
        f"calibrate: {calibration['spills']} spills of {calibration['preset']} fitted in "
        f"{calibration['wall_s']:.0f} s (target {calibration['target_s']:.0f} s)"
    )
    from mu2e_ablate.agents.algorithms import sbx_installed
    from mu2e_ablate.studies import bench_backend

    backend = bench_backend.bench_backend(run) if sbx_installed() else None
    if backend is not None:  # PPO and SAC through SB3 and SBX (the sbx extra)
        write_bench(path, "backend", backend)
        print(bench_backend.summary(backend))
    print(f"wrote {path}")
    return {
        **figures,
        "training": training,
        "ars": ars,
        "mlp_gradient": mlp,
        "tune": tune,
        "tracking": tracking,
        "backend": backend,
    }
