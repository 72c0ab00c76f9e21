"""The word-length table and figure: per row of a request, controller, realisation and word
length, the held-out SDF the fixed-point build loses against the float step, over seeds.

loss_pct = 100 (SDF_float - SDF_fixed) / SDF_float per seed (the mean over the record's
held-out spills of each), then its mean over seeds and the 95 % bootstrap CI of
``report.stats.mean_ci``. ``min_bits`` is the smallest word length of the study at which
the mean loss is at most ``LOSS_TARGET_PCT`` and stays so at every longer word.

The files are the request's (``quantization_stem``): the paper table's are
``tables/quantization.*`` and ``figures/quantization.*``, every other request's (a named
sweep, a ``-m`` multirun) are named after it, so no request overwrites another's.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from mu2e_ablate.experiment.record_sets import code_versions
from mu2e_ablate.experiment.requests import PAPER_TABLE, TableRequest
from mu2e_ablate.report.latex import latex_escape
from mu2e_ablate.report.markdown import md_text, records_stamp
from mu2e_ablate.report.spills import save_figure
from mu2e_ablate.report.stats import mean_ci
from mu2e_ablate.report.table import to_csv
from mu2e_ablate.util.atomic import write_files_atomic
from mu2e_ablate.util.provenance import code_fingerprint, cpu_model, utc_now

LOSS_TARGET_PCT = 0.1
"""The loss a build may have and still count as enough bits [% of the float SDF]."""
LOSS_FLOOR_PCT = 1e-4
"""Where the figure's log axis draws a loss at or below zero [%], with its own marker."""
NO_CI = "[--]"
"""The CI of a loss that has none (one seed: ``report.stats.mean_ci`` gives NaN bounds)."""
REQUEST_FILES = (
    "Each request has its own files: the paper table's are "
    "`tables/quantization.*` and `figures/quantization.png`, a named sweep's "
    "`tables/<sweep>_quantization.*` and `figures/<sweep>/quantization.png`, a `-m` multirun's "
    "`tables/multirun_quantization.*` and `figures/multirun/quantization.png`."
)
"""The generated page's note of where each request's table and figure go."""
KIND_LABELS = {"agent": "agent", "ceiling": "ceiling", "pid": "PID", "pidr": "PID+R"}
COLUMNS = [
    "row", "controller", "realisation", "word_bits", "n_seeds", "sdf_float_mean",
    "sdf_fixed_mean", "loss_pct_mean", "loss_pct_ci_low", "loss_pct_ci_high", "min_bits",
    "multiplies", "adds", "divides", "state_words", "pipelined_ns", "loop_period_us",
]  # fmt: skip


def quantization_frame(q: Any) -> pd.DataFrame:
    """One line per (row, controller, realisation, word length) of ``q`` (``Quantization``)."""
    by_id = {s.run_id: s for s in q.subjects}
    lines = []
    for row in q.request.rows:
        ids = [rid for rid in row.run_ids if rid in by_id]
        for kind in ("agent", "ceiling", "pid", "pidr"):
            entries = {by_id[r].seed: q.entries[(r, kind)] for r in ids if (r, kind) in q.entries}
            if not entries:
                continue
            seeds = sorted(entries)
            first = entries[seeds[0]]
            found = {name.split("/")[0] for e in entries.values() for name in e["entries"]}
            for realisation in [r for r in q.realisations if r in found]:
                for bits in q.word_bits:
                    name = f"{realisation}/{bits}"
                    have = [s for s in seeds if name in entries[s]["entries"]]
                    if not have:
                        continue
                    flt = np.array([entries[s]["sdf_float"] for s in have])
                    fix = np.array([entries[s]["entries"][name] for s in have])
                    mean, low, high = mean_ci(100.0 * (flt - fix) / flt)
                    cost = first["cost"][realisation]  # present: _missing rescored otherwise
                    lines.append(
                        {
                            "row": row.label,
                            "controller": KIND_LABELS[kind],
                            "realisation": realisation,
                            "word_bits": bits,
                            "n_seeds": len(have),
                            "sdf_float_mean": float(flt.mean()),
                            "sdf_fixed_mean": float(fix.mean()),
                            "loss_pct_mean": mean,
                            "loss_pct_ci_low": low,
                            "loss_pct_ci_high": high,
                            **{
                                k: cost[k]
                                for k in (
                                    "multiplies",
                                    "adds",
                                    "divides",
                                    "state_words",
                                    "pipelined_ns",
                                    "loop_period_us",
                                )
                            },
                        }
                    )
    frame = pd.DataFrame(lines, columns=[c for c in COLUMNS if c != "min_bits"])
    frame["min_bits"] = frame.groupby(["row", "controller", "realisation"])[
        "loss_pct_mean"
    ].transform(lambda s: _min_bits(frame.loc[s.index, "word_bits"].to_numpy(), s.to_numpy()))
    return frame[COLUMNS]


def _min_bits(bits: np.ndarray, loss: np.ndarray) -> float:
    """The smallest word length from which every longer one loses at most the target."""
    order = np.argsort(bits)
    best = math.nan
    for b, lost in zip(bits[order][::-1], loss[order][::-1]):
        if not lost <= LOSS_TARGET_PCT:
            break
        best = float(b)
    return best


def _summary(frame: pd.DataFrame) -> pd.DataFrame:
    """Per (row, controller, realisation): min_bits, and the loss at 18 bits."""
    keys = ["row", "controller", "realisation"]
    out = frame.groupby(keys, sort=False).first()[
        ["min_bits", "multiplies", "state_words", "pipelined_ns"]
    ]
    at18 = frame[frame["word_bits"] == 18].set_index(keys)
    for col in ("loss_pct_mean", "loss_pct_ci_low", "loss_pct_ci_high"):
        out[f"{col}_18"] = at18[col] if len(at18) else math.nan
    return out.reset_index()


def quantization_markdown(frame: pd.DataFrame, provenance: dict[str, Any]) -> str:
    summary = _summary(frame)
    longest = max(provenance["word_bits"])
    lines = [
        "# Word length: the SDF each exported controller loses in fixed point",
        "",
        records_stamp("quantize", provenance) + ".",
        "",
        f"Loss = 100 (SDF float - SDF fixed) / SDF float on each record's held-out spills, mean over "
        f"seeds with its 95 % CI; min bits: the shortest word of {provenance['word_bits']} "
        f"from which every longer one loses at most {LOSS_TARGET_PCT} %; `{NO_CI}`: no CI (one "
        "seed), `--`: not scored at 18 bits. Cost per control step at the deploy config's "
        "build; latency pipelined at 250 MHz, against the 100 us loop.",
        "",
        "| row | controller | realisation | min bits | loss at 18 bits [%] | multiplies | state words | latency [ns] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, r in summary.iterrows():
        mb = f"> {longest}" if not math.isfinite(r["min_bits"]) else f"{int(r['min_bits'])}"
        at18 = _loss_text(r["loss_pct_mean_18"], r["loss_pct_ci_low_18"], r["loss_pct_ci_high_18"])
        lines.append(
            f"| {md_text(r['row'])} | {r['controller']} | {r['realisation']} | {mb} | {at18} | "
            f"{int(r['multiplies'])} | {int(r['state_words'])} | {r['pipelined_ns']:.0f} |"
        )
    lines += ["", f"Every word length: `tables/{provenance['stem']}.csv`. {REQUEST_FILES}", ""]
    return "\n".join(lines)


def _printed(summary: pd.DataFrame) -> pd.DataFrame:
    """The summary as the command prints it: the loss at 18 bits as the page writes it
    (``_loss_text``: no ``nan`` for a CI that one seed cannot give)."""
    loss = [
        _loss_text(r["loss_pct_mean_18"], r["loss_pct_ci_low_18"], r["loss_pct_ci_high_18"])
        for _, r in summary.iterrows()
    ]
    out = summary[["row", "controller", "realisation", "min_bits"]].copy()
    out["loss_pct_18"] = loss
    for col in ("multiplies", "state_words", "pipelined_ns"):
        out[col] = summary[col]
    return out


def _loss_text(mean: float, low: float, high: float) -> str:
    """``+0.012 [+0.003, +0.021]``; ``+0.012 [--]`` without a CI (one seed); ``--`` unscored."""
    if not math.isfinite(mean):
        return "--"
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"{mean:+.3f} {NO_CI}"
    return f"{mean:+.3f} [{low:+.3f}, {high:+.3f}]"


def quantization_latex(frame: pd.DataFrame) -> str:
    summary = _summary(frame)
    out = [
        r"\begin{tabular}{lllrrr}",
        r"\toprule",
        r"Row & Controller & Realisation & Min.\ bits & Loss at 18 bits [\%] & Multiplies \\",
        r"\midrule",
    ]
    for _, r in summary.iterrows():
        mb = "$>32$" if not math.isfinite(r["min_bits"]) else f"{int(r['min_bits'])}"
        loss = r["loss_pct_mean_18"]
        cell = "--" if not math.isfinite(loss) else f"${loss:+.3f}$"
        row = latex_escape(str(r["row"]))
        out.append(
            f"{row} & {r['controller']} & {r['realisation']} & {mb} & {cell} & {int(r['multiplies'])} \\\\"
        )
    out += [r"\bottomrule", r"\end{tabular}", ""]
    return "\n".join(out)


def loss_plot(frame: pd.DataFrame) -> Figure:
    """SDF lost against word length, one panel per controller, a line per (row,
    realisation) with its CI band over seeds, on a log axis. A loss at or below zero (the
    build as good as the float step, or better) has no place on it: it is drawn at
    ``LOSS_FLOOR_PCT`` with a hollow down-triangle, which the legend names."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(dict.fromkeys(frame["controller"]))
    fig, axes = plt.subplots(
        1, max(len(kinds), 1), figsize=(4.2 * max(len(kinds), 1), 3.6), squeeze=False
    )
    for ax, kind in zip(axes[0], kinds):
        part = frame[frame["controller"] == kind]
        floored = False
        for (row, realisation), g in part.groupby(["row", "realisation"], sort=False):
            g = g.sort_values("word_bits")
            bits, loss = g["word_bits"].to_numpy(), g["loss_pct_mean"].to_numpy()
            above = loss > 0
            (line,) = ax.plot(
                bits,
                np.maximum(loss, LOSS_FLOOR_PCT),
                "-" if realisation == "direct" else "--",
                marker="o",
                markevery=list(np.flatnonzero(above)),
                ms=3,
                label=f"{row} ({realisation})",
            )
            if not above.all():
                floored = True
                ax.plot(
                    bits[~above],
                    np.full((~above).sum(), LOSS_FLOOR_PCT),
                    ls="none",
                    marker="v",
                    ms=6,
                    mfc="none",
                    color=line.get_color(),  # given, so the next line keeps its own colour
                )
            ax.fill_between(
                bits,
                g["loss_pct_ci_low"].clip(lower=LOSS_FLOOR_PCT),
                g["loss_pct_ci_high"].clip(lower=LOSS_FLOOR_PCT),
                color=line.get_color(),
                alpha=0.15,
            )
        if floored:  # one legend entry for every such point of the panel
            ax.plot([], [], ls="none", marker="v", ms=6, mfc="none", color="k", label=FLOOR_LABEL)
        ax.axhline(LOSS_TARGET_PCT, color="k", lw=0.8, ls=":")
        ax.axvline(18, color="grey", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_title(kind)
        ax.set_xlabel("data and coefficient word [bits]")
        ax.set_ylabel("SDF lost to fixed point [%]")
        ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


FLOOR_LABEL = f"loss at or below 0 (drawn at {LOSS_FLOOR_PCT:g} %)"
"""The legend's name of the points ``loss_plot`` draws at the floor."""


def loss_figure(frame: pd.DataFrame, path: Path) -> list[Path]:
    """``loss_plot`` of ``frame`` written as ``path``.png and .pdf."""
    import matplotlib.pyplot as plt

    fig = loss_plot(frame)
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)


def quantization_stem(request: TableRequest) -> tuple[str, str | None]:
    """Where a request's study goes: its tables' stem (``tables/<stem>.*``) and its figure's
    folder under ``figures/`` (None: ``figures/`` itself). The paper table's are
    ``quantization`` and ``figures/``; every other request's are named after it as a named
    sweep's are (``alpha_quantization``, ``figures/alpha/``), a ``-m`` multirun's after its
    name ``multirun``: never the paper table's files."""
    if request.name == PAPER_TABLE:
        return "quantization", None
    return f"{request.name}_quantization", request.name


def write_quantization(q: Any) -> pd.DataFrame:
    """Write ``tables/<stem>.{csv,md,tex,json}`` (``quantization_stem``) as one unit, and
    the figure ``quantization.{png,pdf}`` in the request's figures folder."""
    results_dir = Path(q.results_dir)
    frame = quantization_frame(q)
    stem, folder = quantization_stem(q.request)
    provenance = {
        "request": q.request.name,
        "stem": stem,
        "rows": [r.label for r in q.request.rows],
        "word_bits": q.word_bits,
        "realisations": q.realisations,
        "code": code_versions([s.record for s in q.subjects]),
        "machines": [f"{cpu_model()}, {os.cpu_count()} cores"],
        "current_code": code_fingerprint(),
        "wall_s": q.wall_s,
        "created": utc_now(),
    }
    out = results_dir / "tables"
    write_files_atomic(
        {
            out / f"{stem}.csv": to_csv(frame),
            out / f"{stem}.md": quantization_markdown(frame, provenance),
            out / f"{stem}.tex": quantization_latex(frame),
            out / f"{stem}.json": json.dumps(provenance, indent=2, default=list) + "\n",
        }
    )
    figures = results_dir / "figures"
    if folder is not None:
        figures = figures / folder
    loss_figure(frame, figures / "quantization")
    print(_printed(_summary(frame)).to_string(index=False))
    print(f"wrote {out / stem}.{{csv,md,tex,json}} and {figures / 'quantization'}.{{png,pdf}}")
    return frame
