"""Performance benchmark: throughput of the simulator and environments.

Writes ``<results_dir>/bench/bench.json`` (merging into an existing file, so later
sections can add their own figures) and prints a summary. Speed-ups are ratios measured
in the same run, so a noisy machine shifts both sides alike.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mu2e_ablate.closed_loop import run_closed_loop
from mu2e_ablate.config import RunConfig
from mu2e_ablate.controllers.pid import PidController, PidGains
from mu2e_ablate.envs import Mu2eSpillEnv, SpillTask
from mu2e_ablate.provenance import utc_now, versions
from mu2e_ablate.seeding import Purpose
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance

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
            run_closed_loop(model, dist, PidController(gains)).sdf(run.sim.fill_bins).mean().backward()

        out["forward_backward_steps_per_s"] = steps / best_of(repeats, forward_backward)
    out["disturbance_draw_s"] = best_of(repeats, lambda: draw_disturbance(run.sim, episodes(batch)))
    return out


def bench_task(run: RunConfig, batch: int, repeats: int) -> float:
    """Env-steps/s of the batched task (reset with disturbance draw, features, rewards)."""
    task = SpillTask(run.sim, run.state, run.reward)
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


def write_bench(path: Path, section: str, figures: dict[str, Any]) -> dict[str, Any]:
    """Merge ``figures`` under ``section`` into the bench file (atomic replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data: dict[str, Any] = {}
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError:
            data = {}
    data[section] = {**figures, "measured": utc_now()}
    data["versions"] = versions()
    data["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)
    return data


def run_bench(run: RunConfig) -> dict[str, Any]:
    torch.set_num_threads(1)
    figures: dict[str, Any] = {"simulator": {}, "task_env_steps_per_s": {}}
    for batch in (1, 64, 1024):
        repeats = 3 if batch < 1024 else 2
        figures["simulator"][f"B={batch}"] = bench_simulator(run, batch, repeats)
        figures["task_env_steps_per_s"][f"B={batch}"] = bench_task(run, batch, repeats)
    figures["gym_env_steps_per_s"] = bench_gym_env(run, 3)
    figures["speedup_batched_B1024_vs_gym_env"] = (
        figures["task_env_steps_per_s"]["B=1024"] / figures["gym_env_steps_per_s"]
    )
    figures["target_B1024_env_steps_per_s"] = 1_000_000
    path = Path(run.results_dir) / "bench" / "bench.json"
    write_bench(path, "simulation", figures)
    for batch in (1, 64, 1024):
        sim = figures["simulator"][f"B={batch}"]
        extra = f", fwd+bwd {sim['forward_backward_steps_per_s']:,.0f}" if "forward_backward_steps_per_s" in sim else ""
        print(
            f"B={batch:5d}: simulator fwd {sim['forward_steps_per_s']:,.0f} steps/s{extra}; "
            f"task (with resets) {figures['task_env_steps_per_s'][f'B={batch}']:,.0f} env-steps/s"
        )
    print(f"gymnasium env (B=1): {figures['gym_env_steps_per_s']:,.0f} env-steps/s; "
          f"batched B=1024 is {figures['speedup_batched_B1024_vs_gym_env']:.0f}x")
    print(f"wrote {path}")
    return figures
