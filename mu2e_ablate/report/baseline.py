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
from mu2e_ablate.task.evaluate import heldout_episodes, heldout_sdfs, simulate
from mu2e_ablate.task.metrics import band_variance_shares, vs_noise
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


BAND_EDGES_HZ = (100.0, 200.0, 500.0, 1000.0)
"""Edges of the frequency bands the presets' ripple lines were calibrated on [Hz]."""


def band_shares(run: RunConfig) -> pd.DataFrame:
    """Share of the unregulated spill's variance per frequency band, mean over the held-out
    spills of every setting seed (what the presets' line amplitudes were fitted to)."""
    episodes = heldout_episodes(run.eval.setting_seeds, run.eval.episodes)
    rate = (
        simulate(run.sim, episodes, unregulated).delivered[:, run.sim.fill_bins :].double().numpy()
    )
    shares = band_variance_shares(rate, run.sim.step_ms, BAND_EDGES_HZ).mean(axis=0)
    bounds = (0.0, *BAND_EDGES_HZ, float("inf"))
    names = [
        f"{lo:g}-{hi:g} Hz" if hi != float("inf") else f">{lo:g} Hz"
        for lo, hi in zip(bounds[:-1], bounds[1:])
    ]
    return pd.DataFrame({"band": names, "variance_share": shares, "preset": run.sim.name})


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
    shares = band_shares(run)
    write_text_atomic(out / "tables" / "band_shares.csv", shares.to_csv(index=False))
    summary = table[["sdf_noise", "sdf_pid", "vs_noise"]].agg(["mean", "median"])
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(summary.to_string(float_format=lambda v: f"{v:.3f}"))
    print(
        "unregulated variance share by band: "
        + ", ".join(f"{b} {s:.2f}" for b, s in zip(shares["band"], shares["variance_share"]))
    )
    print(
        f"wrote {csv}, {out / 'tables' / 'band_shares.csv'} and {', '.join(str(f) for f in figures)}"
    )
    return table
