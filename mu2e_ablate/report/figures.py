"""Figures of a results directory, drawn from its run records (and the headline models).

- ``spill_agent``: one held-out spill of the headline's first seed, noise vs PID vs agent;
- ``learning_curves``: eval SDF against training steps per seed, with each seed's PID level;
- ``forest``: vs_pid and vs_noise with 95 % CIs per table row;
- ``sdf_vs_alpha``: agent, PID and noise SDF against the EMA weight alpha.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy import stats

from mu2e_ablate.report.spills import COLOURS, plot_spills, save_figure
from mu2e_ablate.report.table import aggregate, load_records


def forest(frame: pd.DataFrame, path: Path) -> list[Path]:
    fig = Figure(figsize=(9, 0.45 * len(frame) + 1.4))
    axes = fig.subplots(1, 2, sharey=True)
    y = np.arange(len(frame))[::-1]
    for ax, metric, label in (
        (axes[0], "vs_pid", "v.s. PID [%]"),
        (axes[1], "vs_noise", "v.s. Noise [%]"),
    ):
        mean = frame[f"{metric}_mean"].to_numpy()
        low = frame[f"{metric}_ci_low"].to_numpy()
        high = frame[f"{metric}_ci_high"].to_numpy()
        err = np.vstack(
            [
                mean - np.where(np.isfinite(low), low, mean),
                np.where(np.isfinite(high), high, mean) - mean,
            ]
        )
        for i, row in enumerate(frame["row"]):
            colour = "tab:red" if row == "headline" else "tab:blue"
            ax.errorbar(mean[i], y[i], xerr=err[:, i : i + 1], fmt="o", color=colour, capsize=3)
        ax.axvline(0.0, color="k", lw=0.7, ls=":")
        ax.set_xlabel(label)
    axes[0].set_yticks(y, [f"{r} (n={n})" for r, n in zip(frame["row"], frame["n_seeds"])])
    fig.suptitle("Ablation: mean over seeds with 95 % bootstrap CI")
    fig.tight_layout()
    return save_figure(fig, path)


def learning_curves(results_dir: Path, records: list[dict], path: Path) -> list[Path]:
    fig = Figure(figsize=(8, 4.2))
    ax = fig.subplots()
    cmap = matplotlib.colormaps.get_cmap("viridis")
    seeds = sorted({r["seed"] for r in records})
    for record in sorted(records, key=lambda r: r["seed"]):
        curve_path = results_dir / "runs" / record["run_id"] / "curve.csv"
        if not curve_path.is_file():
            continue
        curve = pd.read_csv(curve_path)
        colour = cmap(seeds.index(record["seed"]) / max(len(seeds) - 1, 1))
        ax.plot(
            curve["timesteps"],
            curve["eval_sdf"],
            color=colour,
            lw=1.2,
            label=f"seed {record['seed']}",
        )
        ax.axhline(record["sdf_pid"], color=colour, lw=0.8, ls="--")
    ax.set_xlabel("training env-steps")
    ax.set_ylabel("eval SDF (curve spills)")
    ax.set_title("Headline agent: learning curves (dashed: tuned PID, held-out spills)")
    ax.legend(fontsize=7, ncol=3, frameon=False)
    fig.tight_layout()
    return save_figure(fig, path)


def curve_band(values: np.ndarray) -> tuple[float, float, float]:
    """Mean over seeds and its 95 % bootstrap band (percentile, 999 resamples, fixed rng)."""
    if values.size < 2 or np.allclose(values, values[0]):
        return float(values.mean()), float(values.mean()), float(values.mean())
    res = stats.bootstrap(
        (values,), np.mean, n_resamples=999, method="percentile", rng=np.random.default_rng(0)
    )
    return (
        float(values.mean()),
        float(res.confidence_interval.low),
        float(res.confidence_interval.high),
    )


def _curve_pid_sdf(record: dict) -> float:
    """The run's PID on its learning-curve spills, for records that predate ``curve_pid_sdf``."""
    from mu2e_ablate.config.schema import SimConfig
    from mu2e_ablate.controllers.pid import PidController, PidGains
    from mu2e_ablate.sim import Episode
    from mu2e_ablate.sim.seeding import Purpose
    from mu2e_ablate.task.evaluate import simulate

    sim = SimConfig(**record["config"]["sim"])
    episodes = [
        Episode(record["seed"], Purpose.CURVE, i)
        for i in range(record["config"]["train"]["curve_episodes"])
    ]
    trace = simulate(sim, episodes, PidController(PidGains(**record["pid_gains"])))
    return float(trace.sdf(sim.fill_bins).mean())


def curves_by_row(
    results_dir: Path, frame: pd.DataFrame, records: list[dict], path: Path
) -> list[Path] | None:
    """Every row's learning curve relative to its seed's PID on the same curve spills [%]:
    the mean over seeds with a 95 % bootstrap band, one panel per row."""
    by_group: dict[str, list[pd.Series]] = {}
    for record in records:
        curve_path = results_dir / "runs" / record["run_id"] / "curve.csv"
        reference = record.get("curve_pid_sdf") or _curve_pid_sdf(record)
        if curve_path.is_file():
            curve = pd.read_csv(curve_path).set_index("timesteps")["eval_sdf"]
            by_group.setdefault(record["group_id"], []).append(
                100.0 * (curve - reference) / reference
            )
    rows = [(r["row"], r["group_id"]) for _, r in frame.iterrows() if r["group_id"] in by_group]
    if not rows:
        return None
    cols = min(4, len(rows))
    nrows = -(-len(rows) // cols)
    fig = Figure(figsize=(3.0 * cols, 2.3 * nrows + 0.6))
    axes = np.atleast_1d(fig.subplots(nrows, cols, squeeze=False, sharey=True)).ravel()
    for ax, (name, gid) in zip(axes, rows):
        table = pd.concat(by_group[gid], axis=1).dropna()  # steps every seed has
        band = np.array([curve_band(table.loc[step].to_numpy()) for step in table.index])
        steps = table.index.to_numpy() / 1e3
        ax.fill_between(steps, band[:, 1], band[:, 2], color="tab:blue", alpha=0.25, lw=0)
        ax.plot(steps, band[:, 0], color="tab:blue", lw=1.2)
        ax.axhline(0.0, color="k", lw=0.6, ls=":")
        ax.set_title(f"{name} (n={table.shape[1]})", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(rows) :]:
        ax.set_visible(False)
    fig.supxlabel("training env-steps [thousands]", fontsize=8)
    fig.supylabel("curve SDF vs PID [%]", fontsize=8)
    fig.suptitle(
        "Learning curves relative to the PID on the same spills: mean over seeds, 95 % bootstrap band",
        fontsize=9,
    )
    fig.tight_layout()
    return save_figure(fig, path)


def sdf_vs_alpha(frame: pd.DataFrame, path: Path) -> list[Path] | None:
    ema = frame[
        (frame["reward"] == "ema")
        & (frame["policy"] == "pid")
        & (frame["algo"] == "ppo")
        & (frame["state"] == "pid_act")
    ].sort_values("alpha")
    if ema["alpha"].nunique() < 2:
        return None
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.plot(ema["alpha"], ema["sdf_agent_mean"], "o-", color=COLOURS["Agent"], label="agent")
    ax.plot(ema["alpha"], ema["sdf_pid_mean"], "s--", color=COLOURS["PID"], label="tuned PID")
    ax.plot(ema["alpha"], ema["sdf_noise_mean"], "^:", color=COLOURS["Noise"], label="noise")
    ax.set_xlabel(r"EMA weight $\alpha$ of the reward")
    ax.set_ylabel("mean held-out SDF over seeds")
    ax.legend(frameon=False)
    fig.tight_layout()
    return save_figure(fig, path)


def spill_agent(results_dir: Path, record: dict, path: Path) -> list[Path]:
    """One figure spill of the record's seed: noise, the PID the run was scored against, its agent."""
    from stable_baselines3 import PPO, SAC

    from mu2e_ablate.agents.controller import PolicyController
    from mu2e_ablate.config.schema import SimConfig
    from mu2e_ablate.controllers.pid import PidController, PidGains
    from mu2e_ablate.sim import Episode
    from mu2e_ablate.sim.seeding import Purpose
    from mu2e_ablate.task.closed_loop import unregulated
    from mu2e_ablate.task.evaluate import simulate

    sim = SimConfig(**record["config"]["sim"])
    algo = PPO if record["algo"] == "ppo" else SAC
    model = algo.load(results_dir / "runs" / record["run_id"] / "model.zip", device="cpu")
    episode = [Episode(record["seed"], Purpose.FIGURE, 0)]
    traces = {
        "Noise": simulate(sim, episode, unregulated),
        "PID": simulate(sim, episode, PidController(PidGains(**record["pid_gains"]))),
        "Agent": simulate(sim, episode, PolicyController(model.policy, record["features"])),
    }
    title = f"Held-out spill, setting seed {record['seed']}: {record['algo'].upper()} agent"
    return plot_spills(traces, sim.step_ms, sim.fill_bins, title, path)


STRUCTURES = {
    "PID actor\n(P, I, D, Act)": {"PPO": "headline", "SAC": "sac", "BPTT": "bptt_headline"},
    "PID+R actor\n(+ resonators)": {
        "PPO": "resonator",
        "SAC": "resonator_sac",
        "BPTT": "bptt_resonator",
    },
}
"""Rows of the structure x optimiser figure: actor structure -> optimiser -> table row."""
OPTIMISER_COLOURS = {"fixed": "0.45", "PPO": "tab:blue", "SAC": "tab:orange", "BPTT": "tab:green"}


def structure_by_optimiser(records: list[dict], path: Path) -> list[Path] | None:
    """Held-out SDF per seed (points) and mean (bar) of each actor structure under each
    optimiser, beside the fixed baselines of that structure (tuned PID, PID+R)."""
    by_row: dict[str, dict[int, dict]] = {}
    for record in records:
        by_row.setdefault(record.get("row", ""), {})[record["seed"]] = record
    if not any(row in by_row for rows in STRUCTURES.values() for row in rows.values()):
        return None
    fig = Figure(figsize=(8.5, 4.4))
    ax = fig.subplots()
    ticks, labels, x, lowest = [], [], 0.0, 1.0
    for s, (structure, rows) in enumerate(STRUCTURES.items()):
        present = [by_row.get(row, {}) for row in rows.values()]
        seeds = {seed: rec for recs in present for seed, rec in recs.items()}
        fixed_key, fixed_name = ("sdf_pid", "tuned PID") if s == 0 else ("sdf_pidr", "PID+R")
        columns = [(fixed_name, "fixed", [r[fixed_key] for r in seeds.values()])]
        columns += [
            (opt, opt, [r["sdf_agent"] for r in by_row.get(row, {}).values()])
            for opt, row in rows.items()
        ]
        for name, kind, values in columns:
            if values:
                lowest = min(lowest, *values)
                ax.bar(
                    x, float(np.mean(values)), width=0.7, color=OPTIMISER_COLOURS[kind], alpha=0.35
                )
                jitter = np.linspace(-0.18, 0.18, len(values)) if len(values) > 1 else np.zeros(1)
                ax.plot(x + jitter, values, "o", ms=3.5, color=OPTIMISER_COLOURS[kind])
            ticks.append(x)
            labels.append(name)
            x += 1.0
        ax.text(
            x - 2.5,
            1.005,
            structure.replace("\n", " "),
            ha="center",
            va="bottom",
            fontsize=8,
            transform=ax.get_xaxis_transform(),
        )
        x += 0.8
    ax.set_xticks(ticks, labels, fontsize=8)
    ax.set_ylabel("held-out SDF (per seed: points; mean: bar)")
    ax.set_ylim(max(0.0, min(0.5, lowest - 0.03)), 1.0)  # every seed's point in view
    ax.set_title("Actor structure x optimiser", pad=16)
    fig.tight_layout()
    return save_figure(fig, path)


def write_figures(results_dir: str | Path) -> list[Path]:
    results_dir = Path(results_dir)
    records = load_records(results_dir)
    frame = aggregate(records)
    out = results_dir / "figures"
    written = forest(frame, out / "forest")
    headline_id = frame.loc[frame["row"] == "headline", "group_id"]
    group = headline_id.iloc[0] if len(headline_id) else frame["group_id"].iloc[-1]
    recs = [r for r in records.done if r["group_id"] == group]
    written += learning_curves(results_dir, recs, out / "learning_curves")
    alpha = sdf_vs_alpha(frame, out / "sdf_vs_alpha")
    written += alpha or []
    written += structure_by_optimiser(records.done, out / "structure_optimiser") or []
    written += curves_by_row(results_dir, frame, records.done, out / "curves_by_row") or []
    first = min(recs, key=lambda r: r["seed"])
    written += spill_agent(results_dir, first, out / "spill_agent")
    print(
        f"wrote {len([w for w in written if w.suffix == '.png'])} figures (PNG + PDF) under {out}"
    )
    return written
