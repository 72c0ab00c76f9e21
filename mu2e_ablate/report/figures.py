"""Figures of a table request, drawn from its run records (and the reference row's models).

The reference row is the request's (the sweep file's ``reference:``), the last row when it has
none.

- ``spill_agent``: one held-out spill of the reference row's first seed, noise vs PID vs agent;
- ``learning_curves``: the reference row's eval SDF against training steps per seed, with
  each seed's PID level;
- ``forest``: vs_pid and vs_noise with 95 % CIs per table row;
- ``sdf_vs_alpha``: agent, PID and noise SDF against the EMA weight alpha;
- ``structure_optimiser`` and ``curves_by_row``: see their functions.

Every file is read through ``record_file``, which keeps it inside the results dir. Row
labels are user text: they are drawn as plain text (``$`` is no mathtext here).

``write_figures`` reads every file and draws every figure before it writes the first one: a
refusal (a curve file that is not one, a model that is missing or corrupt, a link out of the
results dir) leaves the figures as they were. Each ``<name>_figure`` draws; ``<name>`` draws
and writes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from mu2e_ablate.config.bounds import ConfigError, shown
from mu2e_ablate.experiment.record_sets import Records, check_models, load_records
from mu2e_ablate.experiment.records import RECORD, RecordError, record_file
from mu2e_ablate.experiment.requests import TableRequest
from mu2e_ablate.report.spills import COLOURS, plot_spills, save_figure
from mu2e_ablate.report.stats import curve_band
from mu2e_ablate.report.table import aggregate
from mu2e_ablate.task.closed_loop import SpillTrace

if TYPE_CHECKING:
    from mu2e_ablate.config.schema import StateConfig


def plain(text: str) -> str:
    """``text`` for a matplotlib label, shown as typed: a ``$`` would start mathtext."""
    return str(text).replace("$", r"\$")


def spill_steps(record: dict) -> int:
    """Control steps of one spill of the record's simulator (env-steps per training spill)."""
    return int(record["config"]["sim"]["n_steps"])


CURVE_COLUMNS = ("timesteps", "eval_sdf")
"""The columns of a run's ``curve.csv`` the figures read."""


def read_curve(results_dir: Path, record: dict) -> pd.DataFrame | None:
    """The run's learning curve (``curve.csv``), None when it has none.

    Raises:
        RecordError: the file leads outside the results dir, or is no curve (not CSV text,
            a column of ``CURVE_COLUMNS`` missing or not numbers), naming it.
    """
    path = record_file(results_dir, record, "curve.csv")
    if not path.is_file():
        return None
    try:
        curve = pd.read_csv(path)
    except (ValueError, UnicodeDecodeError) as err:  # pandas' ParserError, EmptyDataError
        why = str(err).splitlines()[0] if str(err) else type(err).__name__
    else:
        bad = [c for c in CURVE_COLUMNS if not pd.api.types.is_numeric_dtype(curve.get(c))]
        if not bad:
            return curve
        why = f"no numeric column {', '.join(bad)}"
    raise RecordError(
        f"curve file {path} is no learning curve ({shown(why, 80)}): accepted the CSV its "
        f"run wrote, with numeric columns {', '.join(CURVE_COLUMNS)}; delete {path.parent} "
        "and rerun its sweep to train it again"
    )


def line_records(line: pd.Series, records: Records) -> list[dict]:
    """The done records of one line of the aggregated table (its ``run_ids``, space-separated)."""
    return records.done_of(str(line["run_ids"]).split())


def forest(frame: pd.DataFrame, path: Path) -> list[Path]:
    return save_figure(forest_figure(frame), path)


def forest_figure(frame: pd.DataFrame) -> Figure:
    """vs_pid and vs_noise with their 95 % CIs, one line per row, the reference in red."""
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
        for i, reference in enumerate(frame["reference"]):
            colour = "tab:red" if reference else "tab:blue"
            ax.errorbar(mean[i], y[i], xerr=err[:, i : i + 1], fmt="o", color=colour, capsize=3)
        ax.axvline(0.0, color="k", lw=0.7, ls=":")
        ax.set_xlabel(label)
    axes[0].set_yticks(y, [plain(f"{r} (n={n})") for r, n in zip(frame["row"], frame["n_seeds"])])
    fig.suptitle("Ablation: mean over seeds with 95 % bootstrap CI")
    fig.tight_layout()
    return fig


def learning_curves(results_dir: Path, records: list[dict], label: str, path: Path) -> list[Path]:
    return save_figure(learning_curves_figure(results_dir, records, label), path)


def learning_curves_figure(results_dir: Path, records: list[dict], label: str) -> Figure:
    """The eval SDF of each seed's run against training spills, with its PID level."""
    fig = Figure(figsize=(8, 4.2))
    ax = fig.subplots()
    cmap = matplotlib.colormaps.get_cmap("viridis")
    seeds = sorted({r["seed"] for r in records})
    for record in sorted(records, key=lambda r: r["seed"]):
        curve = read_curve(results_dir, record)
        if curve is None:
            continue
        colour = cmap(seeds.index(record["seed"]) / max(len(seeds) - 1, 1))
        ax.plot(
            curve["timesteps"] / spill_steps(record),
            curve["eval_sdf"],
            color=colour,
            lw=1.2,
            label=f"seed {record['seed']}",
        )
        ax.axhline(record["sdf_pid"], color=colour, lw=0.8, ls="--")
    ax.set_xlabel("training spills")
    ax.set_ylabel("eval SDF (curve spills)")
    ax.set_title(plain(f"{label}: learning curves (dashed: tuned PID, held-out spills)"))
    ax.legend(fontsize=7, ncol=3, frameon=False)
    fig.tight_layout()
    return fig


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
    results_dir: Path, frame: pd.DataFrame, records: Records, path: Path
) -> list[Path] | None:
    fig = curves_by_row_figure(results_dir, frame, records)
    return None if fig is None else save_figure(fig, path)


def curves_by_row_figure(results_dir: Path, frame: pd.DataFrame, records: Records) -> Figure | None:
    """Every row's learning curve relative to its seed's PID on the same curve spills [%]:
    the mean over seeds with a 95 % bootstrap band, one panel per row."""
    by_row: dict[str, list[pd.Series]] = {}
    for _, line in frame.iterrows():
        for record in line_records(line, records):
            curve = read_curve(results_dir, record)
            if curve is not None:
                reference = record.get("curve_pid_sdf") or _curve_pid_sdf(record)
                # training spills, not env-steps: algorithms that count steps differently compare
                curve.index = curve["timesteps"] / spill_steps(record)
                values = curve["eval_sdf"]
                by_row.setdefault(line["row"], []).append(100.0 * (values - reference) / reference)
    rows = [(r, r) for r in frame["row"] if r in by_row]
    if not rows:
        return None
    cols = min(4, len(rows))
    nrows = -(-len(rows) // cols)
    fig = Figure(figsize=(3.0 * cols, 2.3 * nrows + 0.6))
    axes = np.atleast_1d(fig.subplots(nrows, cols, squeeze=False, sharey=True)).ravel()
    for ax, (name, key) in zip(axes, rows):
        table = pd.concat(by_row[key], axis=1).dropna()  # steps every seed has
        band = np.array([curve_band(table.loc[step].to_numpy()) for step in table.index])
        steps = table.index.to_numpy()
        ax.fill_between(steps, band[:, 1], band[:, 2], color="tab:blue", alpha=0.25, lw=0)
        ax.plot(steps, band[:, 0], color="tab:blue", lw=1.2)
        ax.axhline(0.0, color="k", lw=0.6, ls=":")
        ax.set_title(plain(f"{name} (n={table.shape[1]})"), fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(rows) :]:
        ax.set_visible(False)
    fig.supxlabel("training spills", fontsize=8)
    fig.supylabel("curve SDF vs PID [%]", fontsize=8)
    fig.suptitle(
        "Learning curves relative to the PID on the same spills: mean over seeds, 95 % bootstrap band",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def sdf_vs_alpha(frame: pd.DataFrame, path: Path) -> list[Path] | None:
    fig = sdf_vs_alpha_figure(frame)
    return None if fig is None else save_figure(fig, path)


def sdf_vs_alpha_figure(frame: pd.DataFrame) -> Figure | None:
    """Agent, PID and noise SDF against the EMA weight alpha of the neuralized PID's rows
    (state P, I, D, Act), one agent line per algorithm with two alphas or more; None when
    no algorithm has them."""
    ema = frame[
        (frame["reward"] == "ema") & (frame["policy"] == "pid") & (frame["state"] == "pid_act")
    ].sort_values("alpha")
    swept = [algo for algo, rows in ema.groupby("algo", sort=False) if rows["alpha"].nunique() > 1]
    if not swept:
        return None
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for algo in swept:
        rows = ema[ema["algo"] == algo]
        label = "agent" if len(swept) == 1 else f"{str(algo).upper()} agent"
        colour = COLOURS["Agent"] if len(swept) == 1 else optimiser_colour(str(algo))
        ax.plot(rows["alpha"], rows["sdf_agent_mean"], "o-", color=colour, label=label)
    rows = ema[ema["algo"] == swept[0]]
    ax.plot(rows["alpha"], rows["sdf_pid_mean"], "s--", color=COLOURS["PID"], label="tuned PID")
    ax.plot(rows["alpha"], rows["sdf_noise_mean"], "^:", color=COLOURS["Noise"], label="noise")
    ax.set_xlabel(r"EMA weight $\alpha$ of the reward")
    ax.set_ylabel("mean held-out SDF over seeds")
    ax.legend(frameon=False)
    fig.tight_layout()
    return fig


@dataclass(frozen=True)
class SpillFigure:
    """What the spill figure draws (``plot_spills``'s arguments but the path)."""

    traces: dict[str, SpillTrace]
    step_ms: float
    fill_bins: int
    title: str

    def save(self, path: Path) -> list[Path]:
        return plot_spills(self.traces, self.step_ms, self.fill_bins, self.title, path)


def checked_state(results_dir: Path, record: dict) -> StateConfig:
    """The record's ``StateConfig`` (what its resonators are built from); its feature names
    were checked by ``read_record`` (``records.DONE_KEYS``).

    Raises:
        RecordError: a state config the schema refuses, in one line naming the record file
            and what is wrong (not a traceback from the policy's resonator bank).
    """
    from mu2e_ablate.config.schema import StateConfig

    try:
        return StateConfig(**record["config"]["state"])
    except (ConfigError, TypeError) as err:  # a refused value, or a key the schema has not
        raise RecordError(
            f"run record {record_file(results_dir, record, RECORD)} has a config.state its "
            f"schema refuses ({shown(str(err), 200)}); a record edited by hand, delete it to "
            "rerun the run"
        ) from None


def spill_agent(results_dir: Path, record: dict, path: Path) -> list[Path]:
    """One figure spill of the record's seed: noise, the PID the run was scored against, its agent."""
    return spill_figure(results_dir, record).save(path)


def spill_figure(results_dir: Path, record: dict) -> SpillFigure:
    """The spills of ``spill_agent``, simulated (the run's model loaded).

    Raises:
        RecordError: the run's model file is missing (or leads out of the results dir), or
            its record's state config is refused (``checked_state``).
    """
    from mu2e_ablate.agents.algorithms import load_agent
    from mu2e_ablate.agents.controller import PolicyController
    from mu2e_ablate.config.schema import SimConfig
    from mu2e_ablate.controllers.pid import PidController, PidGains
    from mu2e_ablate.sim import Episode
    from mu2e_ablate.sim.seeding import Purpose
    from mu2e_ablate.task.closed_loop import unregulated
    from mu2e_ablate.task.evaluate import simulate
    from mu2e_ablate.task.features import resonator_bank

    state = checked_state(results_dir, record)  # before the model: its features name columns
    sim = SimConfig(**record["config"]["sim"])
    bank = resonator_bank(state, sim)  # the run's resonators
    model_path = record_file(results_dir, record, "model.zip")
    if not model_path.is_file():
        raise RecordError(
            f"model file {model_path} of done run {record['run_id']} is missing: accepted the "
            f"model.zip its run wrote; delete {model_path.parent} and rerun its sweep to train it again"
        )
    model = load_agent(record, model_path)
    episode = [Episode(record["seed"], Purpose.FIGURE, 0)]
    traces = {
        "Noise": simulate(sim, episode, unregulated),
        "PID": simulate(sim, episode, PidController(PidGains(**record["pid_gains"]))),
        "Agent": simulate(sim, episode, PolicyController(model.policy, record["features"], bank)),
    }
    title = f"Held-out spill, setting seed {record['seed']}: {record['algo'].upper()} agent"
    return SpillFigure(traces, sim.step_ms, sim.fill_bins, title)


STRUCTURES: dict[str, dict[str, Any]] = {
    "PID actor\n(P, I, D, Act)": {
        "actor": {"policy": "pid", "state": "pid_act"},
        "fixed": ("sdf_pid", "tuned PID"),
    },
    "PID+R actor\n(+ resonators)": {
        "actor": {"policy": "pid", "state": "pid_act_res"},
        "fixed": ("sdf_pidr", "PID+R"),
    },
}
"""The actor structures of the structure x optimiser figure: the axes of their runs' actor,
and their fixed baseline (record key, name)."""
OPTIMISER_REWARDS: tuple[dict[str, Any], ...] = (
    {"reward": "ema", "alpha": 0.5},
    {"reward": "sdf", "alpha": None},
)
"""The rewards optimisers are compared under: the RL rows' (-EMA at the paper's weight) and
the SDF itself; an algorithm that reads no reward (BPTT) fills its cell under none."""
INITS = ("pid", "zero")
"""The starts of a structure's runs, in cell order."""


@dataclass(frozen=True)
class Cell:
    """One optimiser of a structure: a table row whose runs have its axes."""

    label: str
    """``ALGO``, ``-SDF`` under the SDF reward, ``-0`` from zero weights (``PPO-SDF``)."""
    row: str
    algo: str
    variant: bool
    """Not the algorithm's first cell in its structure: another reward or start (hatched)."""


def _axes(record: dict) -> dict[str, Any]:
    """What a run is, as the structure x optimiser cells name it."""
    axes = {key: record.get(key) for key in ("policy", "state", "algo", "reward", "alpha")}
    axes["init"] = record.get("config", {}).get("policy", {}).get("init")
    return axes


def _cell_key(axes: dict[str, Any]) -> tuple[int, int, int, str] | None:
    """The sort key of an optimiser cell: the algorithm's place in the registry, the
    reward's in ``OPTIMISER_REWARDS``, the start's in ``INITS``; None for runs of no cell."""
    from mu2e_ablate.agents.algorithms import REGISTRY

    algos = list(REGISTRY)
    if axes["init"] not in INITS:
        return None
    if axes["reward"] is None:  # an algorithm that reads no reward
        reward = 0
    else:
        wanted = [
            k for k, r in enumerate(OPTIMISER_REWARDS) if all(axes[a] == v for a, v in r.items())
        ]
        if not wanted:
            return None
        reward = wanted[0]
    algo = str(axes["algo"])
    place = algos.index(algo) if algo in algos else len(algos)
    return place, reward, INITS.index(axes["init"]), algo


def _label(axes: dict[str, Any]) -> str:
    sdf = "-SDF" if axes["reward"] == "sdf" else ""
    return f"{str(axes['algo']).upper()}{sdf}{'-0' if axes['init'] == 'zero' else ''}"


def structure_cells(frame: pd.DataFrame, records: Records) -> dict[str, list[Cell]]:
    """Per structure of ``STRUCTURES``, its optimiser cells found in the table: every algorithm
    of the registry (and any other a record names) under each reward of ``OPTIMISER_REWARDS``
    and start of ``INITS`` that a row's runs have, filled by the first such row (by label)."""
    axes: dict[str, dict[str, Any]] = {}
    for _, line in frame.iterrows():
        recs = line_records(line, records)
        if recs:
            axes.setdefault(line["row"], _axes(recs[0]))
    cells: dict[str, list[Cell]] = {}
    for structure, spec in STRUCTURES.items():
        found: dict[tuple[int, int, int, str], str] = {}
        for row, have in axes.items():
            key = _cell_key(have)
            if key is not None and all(have[k] == v for k, v in spec["actor"].items()):
                found.setdefault(key, row)
        cells[structure], seen = [], set()
        for key, row in sorted(found.items()):
            cells[structure].append(Cell(_label(axes[row]), row, key[3], key[3] in seen))
            seen.add(key[3])
    return cells


def optimiser_colour(algo: str) -> Any:
    """The colour of an algorithm's cells: its place in the registry on ``tab10`` (grey, the
    fixed baselines' colour, left out)."""
    from mu2e_ablate.agents.algorithms import REGISTRY

    tab10 = matplotlib.colormaps["tab10"]
    palette = [tab10(k) for k in range(10) if k != 7]
    algos = list(REGISTRY)
    place = algos.index(algo) if algo in algos else len(algos)
    return palette[place % len(palette)]


FIXED_COLOUR = "0.45"
"""The fixed baselines' colour in the structure x optimiser figure."""


def structure_by_optimiser(frame: pd.DataFrame, records: Records, path: Path) -> list[Path] | None:
    fig = structure_by_optimiser_figure(frame, records)
    return None if fig is None else save_figure(fig, path)


def structure_by_optimiser_figure(frame: pd.DataFrame, records: Records) -> Figure | None:
    """Held-out SDF per seed (points) and mean (bar) of each actor structure under each
    optimiser, beside the fixed baseline of that structure (tuned PID, PID+R); None when the
    table has fewer than two of the cells (no optimisers to compare)."""
    by_row: dict[str, dict[int, dict]] = {
        line["row"]: {r["seed"]: r for r in line_records(line, records)}
        for _, line in frame.iterrows()
    }
    cells = structure_cells(frame, records)
    if sum(len(found) for found in cells.values()) < 2:
        return None
    fig = Figure(figsize=(max(12.0, 0.75 * sum(len(c) + 1 for c in cells.values()) + 2), 4.4))
    ax = fig.subplots()
    ticks, labels, x, lowest = [], [], 0.0, 1.0
    for structure, found in cells.items():
        if not found:
            continue
        first = x
        present = [by_row.get(cell.row, {}) for cell in found]
        seeds = {seed: rec for recs in present for seed, rec in recs.items()}
        fixed_key, fixed_name = STRUCTURES[structure]["fixed"]
        columns = [(fixed_name, FIXED_COLOUR, False, [r[fixed_key] for r in seeds.values()])]
        columns += [
            (
                cell.label,
                optimiser_colour(cell.algo),
                cell.variant,
                [r["sdf_agent"] for r in recs.values()],
            )
            for cell, recs in zip(found, present)
        ]
        for name, colour, variant, values in columns:
            if values:
                lowest = min(lowest, *values)
                ax.bar(
                    x,
                    float(np.mean(values)),
                    width=0.7,
                    color=colour,
                    alpha=0.35,
                    hatch="//" if variant else None,
                )
                jitter = np.linspace(-0.18, 0.18, len(values)) if len(values) > 1 else np.zeros(1)
                ax.plot(
                    x + jitter,
                    values,
                    "o",
                    ms=3.5,
                    color=colour,
                    mfc="none" if variant else colour,
                )
            ticks.append(x)
            labels.append(name)
            x += 1.0
        ax.text(
            (first + x - 1.0) / 2,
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
    return fig


def reference_line(frame: pd.DataFrame, request: TableRequest) -> pd.Series:
    """The table's line of the request's reference row (the sweep file's ``reference:``);
    the last line when the request has none."""
    chosen = frame[frame["row"] == request.reference] if request.reference else frame.iloc[:0]
    return chosen.iloc[0] if len(chosen) else frame.iloc[-1]


def write_figures(results_dir: str | Path, request: TableRequest) -> list[Path]:
    """Draw the request's figures under ``figures/`` (``figures/<sweep>/`` for a named sweep
    other than the paper's table); returns the files written.

    Every record, curve and model is read, and every figure drawn, before the first file is
    written: a refusal (``RecordError``) leaves the figures as they were."""
    results_dir = Path(results_dir)
    check_models(results_dir, request)  # a truncated model.zip: one line, before any figure
    records = load_records(results_dir, request)
    frame = aggregate(records, request)
    out = results_dir / "figures"
    if request.stem != "ablation":
        out = out / request.stem
    drawn: dict[str, Figure | None] = {"forest": forest_figure(frame)}
    # The reference row's runs (the last row's without one): its curves and one spill.
    line = reference_line(frame, request)
    recs = line_records(line, records)
    if recs:
        drawn["learning_curves"] = learning_curves_figure(results_dir, recs, str(line["row"]))
    drawn["sdf_vs_alpha"] = sdf_vs_alpha_figure(frame)
    drawn["structure_optimiser"] = structure_by_optimiser_figure(frame, records)
    drawn["curves_by_row"] = curves_by_row_figure(results_dir, frame, records)
    spill = spill_figure(results_dir, min(recs, key=lambda r: r["seed"])) if recs else None
    # Everything read and drawn: only now the first write.
    written: list[Path] = []
    for name, fig in drawn.items():
        if fig is not None:
            written += save_figure(fig, out / name)
    if spill is not None:
        written += spill.save(out / "spill_agent")
    print(
        f"wrote {len([w for w in written if w.suffix == '.png'])} figures (PNG + PDF) under {out}"
    )
    return written
