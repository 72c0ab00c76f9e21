"""Noise vs tuned PID on the held-out spills of every setting seed: table and spill figure."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.controllers.gains import tuned_gains
from mu2e_ablate.controllers.pid import PidController
from mu2e_ablate.report.spills import plot_spills
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import unregulated
from mu2e_ablate.task.evaluate import heldout_sdfs, simulate
from mu2e_ablate.task.metrics import vs_noise
from mu2e_ablate.util.atomic import write_text_atomic


def baseline_table(run: RunConfig, show_progress: bool = True) -> pd.DataFrame:
    """Mean held-out SDF of noise and tuned PID per setting seed, with ``vs_noise`` [%]."""
    gains = tuned_gains(run, show_progress)
    seeds = list(run.eval.setting_seeds)
    scores = heldout_sdfs(
        run.sim, seeds, run.eval.episodes, {"noise": unregulated, "pid": PidController(gains)}
    )
    noise, pid = scores["noise"].mean(axis=1), scores["pid"].mean(axis=1)
    table = pd.DataFrame({"setting_seed": seeds, "sdf_noise": noise, "sdf_pid": pid})
    table["vs_noise"] = [vs_noise(p, n) for p, n in zip(pid, noise)]
    return table


def spill_figure(run: RunConfig, setting_seed: int, path: Path) -> list[Path]:
    """One held-out spill of ``setting_seed``, unregulated vs tuned PID."""
    gains = tuned_gains(run, show_progress=False)
    episode = [Episode(setting_seed, Purpose.FIGURE, 0)]
    traces = {
        "Noise": simulate(run.sim, episode, unregulated),
        "PID": simulate(run.sim, episode, PidController(gains)),
    }
    title = f"{run.sim.name} preset, setting seed {setting_seed}"
    return plot_spills(traces, run.sim.step_ms, run.sim.fill_bins, title, path)


def write_baseline_report(run: RunConfig, show_progress: bool = True) -> pd.DataFrame:
    """Print and write ``tables/baseline.csv`` and ``figures/spill_noise_pid`` under results_dir."""
    table = baseline_table(run, show_progress)
    out = Path(run.results_dir)
    csv = out / "tables" / "baseline.csv"
    write_text_atomic(csv, table.to_csv(index=False))
    figures = spill_figure(run, run.eval.setting_seeds[0], out / "figures" / "spill_noise_pid")
    summary = table[["sdf_noise", "sdf_pid", "vs_noise"]].agg(["mean", "median"])
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(summary.to_string(float_format=lambda v: f"{v:.3f}"))
    print(f"wrote {csv} and {', '.join(str(f) for f in figures)}")
    return table
