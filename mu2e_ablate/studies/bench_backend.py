"""``make bench``, section ``backend``: env-steps/s of PPO and SAC through stable-baselines3
(torch) and through SBX (JAX), on the headline's actor (P, I, D, Act) and the resonator
actor, with the rows' own settings, in the same process one after the other.

Each model first learns a short warm-up (SBX compiles its updates there; SB3 has its first
allocations), then the timed stretch continues it, without learning-curve points (their
closed loop is the same for both) and with the actor learning from the start: the rate is
the learner's steady state, and the warm-up's wall time, jit included, is given beside it. Rates alternate between the two
backends over ``repeats`` and each keeps its best, so a burst of other load hits both alike.
"""

from __future__ import annotations

import time
from typing import Any

from mu2e_ablate.config.schema import RunConfig

ROWS = {"headline": "ppo", "resonator": "ppo", "sac": "sac", "resonator_sac": "sac"}
"""The rows timed: the table's PPO and SAC rows on the two actors."""


def _steps(run: RunConfig) -> tuple[int, int]:
    """(warm-up, timed) env-steps of a row: PPO two rollouts each; SAC from past
    ``learning_starts``, then as many gradient-step updates as two PPO rollouts would be
    env-steps a tenth of."""
    spills = run.train.spills
    if run.algo.name == "ppo":
        rollout = run.algo.n_steps * spills
        return rollout, 2 * rollout
    start = run.algo.learning_starts + 20 * spills
    return start - start % spills + spills, 80 * spills


def _rate(overrides: list[str], results_dir: str) -> tuple[float, float, int]:
    """(steady env-steps/s, warm-up wall time [s], timed env-steps) of one model."""
    from mu2e_ablate.agents.training import start_training
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.controllers.gains import tuned_gains

    _, run = compose_run(
        [
            *overrides,
            f"results_dir={results_dir}",
            "train.progress_bar=false",
            "train.actor_warmup=0",  # both backends update their actors throughout
        ]
    )
    warmup, timed = _steps(run)
    # The learner alone: no learning-curve point (its closed loop is the same for both).
    model = start_training(run, tuned_gains(run, show_progress=False)).model
    start = time.perf_counter()
    model.learn(total_timesteps=warmup)
    first = time.perf_counter() - start
    start = time.perf_counter()
    model.learn(total_timesteps=timed, reset_num_timesteps=False)
    return timed / (time.perf_counter() - start), first, timed


def bench_backend(run: RunConfig, repeats: int = 2) -> dict[str, Any]:
    """Env-steps/s of each row of ``ROWS`` through SB3 and SBX, and SBX's ratio to SB3."""
    out: dict[str, Any] = {}
    for row, algo in ROWS.items():
        best: dict[str, float] = {"sb3": 0.0, "sbx": 0.0}
        first: dict[str, float] = {}
        steps = 0
        for _ in range(repeats):
            for backend in ("sb3", "sbx"):
                rate, warm, steps = _rate(
                    [f"experiment={row}", f"algo.backend={backend}"], run.results_dir
                )
                best[backend] = max(best[backend], rate)
                first[backend] = min(first.get(backend, float("inf")), warm)
        out[row] = {
            "algo": algo,
            "timed_env_steps": steps,
            "sb3_env_steps_per_s": best["sb3"],
            "sbx_env_steps_per_s": best["sbx"],
            "speedup_sbx_vs_sb3": best["sbx"] / best["sb3"],
            "sb3_warmup_s": first["sb3"],
            "sbx_warmup_s_jit_included": first["sbx"],
        }
    return out


def summary(figures: dict[str, Any]) -> str:
    """One line per row of the section."""
    return "\n".join(
        f"backend ({row}, {f['algo']}): SB3 {f['sb3_env_steps_per_s']:,.0f} env-steps/s, "
        f"SBX {f['sbx_env_steps_per_s']:,.0f}: {f['speedup_sbx_vs_sb3']:.2f}x "
        f"(warm-up {f['sb3_warmup_s']:.1f} s vs {f['sbx_warmup_s_jit_included']:.1f} s, jit included)"
        for row, f in figures.items()
    )
