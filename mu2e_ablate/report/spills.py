"""Figures drawn from simulated spills (matplotlib, PNG and PDF)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mu2e_ablate.task.closed_loop import SpillTrace  # noqa: E402
from mu2e_ablate.task.metrics import sdf_numpy  # noqa: E402

COLOURS = {"Noise": "0.55", "PID": "tab:blue", "Agent": "tab:red"}


def plot_spills(
    traces: Mapping[str, SpillTrace], step_ms: float, fill_bins: int, title: str, path: Path
) -> list[Path]:
    """Delivered spill rate (top) and command (bottom) of one spill per controller.

    Each trace must hold one spill (B = 1). Writes ``path`` as PNG and PDF; returns both.
    """
    fig, (ax_rate, ax_cmd) = plt.subplots(
        2, 1, figsize=(8, 4.8), sharex=True, gridspec_kw={"height_ratios": [3, 1.2]}
    )
    for label, trace in traces.items():
        rate = trace.delivered[0].double().numpy()
        t_ms = (np.arange(rate.size) + 0.5) * step_ms
        colour = COLOURS.get(label)
        score = float(sdf_numpy(rate, fill_bins))
        ax_rate.plot(t_ms, rate, lw=1.0, color=colour, label=f"{label} (SDF {score:.3f})")
        ax_cmd.plot(t_ms, trace.command[0].double().numpy(), lw=1.0, color=colour)
    ax_rate.axhline(1.0, color="k", lw=0.6, ls=":")
    ax_rate.set_ylabel("spill rate x / nominal")
    ax_rate.set_title(title)
    ax_rate.legend(loc="upper right", fontsize=8, frameon=False)
    ax_cmd.set_ylabel("command a")
    ax_cmd.set_xlabel("time in spill [ms]")
    ax_cmd.set_ylim(-1.05, 1.05)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for suffix in (".png", ".pdf"):
        out = path.with_suffix(suffix)
        fig.savefig(out, dpi=130)
        written.append(out)
    plt.close(fig)
    return written
