"""Figures drawn from simulated spills (matplotlib, PNG and PDF)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from mu2e_ablate.task.closed_loop import SpillTrace
from mu2e_ablate.task.metrics import sdf_numpy

COLOURS = {"Noise": "0.55", "PID": "tab:blue", "Agent": "tab:red"}


def plot_spills(
    traces: Mapping[str, SpillTrace], step_ms: float, fill_bins: int, title: str, path: Path
) -> list[Path]:
    """Delivered spill rate (top) and command (bottom) of one spill per controller.

    Each trace must hold one spill (B = 1). Writes ``path`` as PNG and PDF; returns both.
    """
    fig = Figure(figsize=(8, 4.8))
    (ax_rate, ax_cmd) = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.2]})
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
    return save_figure(fig, path)


def save_figure(fig: Figure, path: Path, dpi: int = 130) -> list[Path]:
    """Write ``fig`` as ``path``.png and .pdf, each atomically (temp file + rename), so a
    crash or a full disk never leaves a truncated figure under the real name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for suffix in ("png", "pdf"):
        out = path.with_suffix(f".{suffix}")
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        try:
            fig.savefig(tmp, dpi=dpi, format=suffix)
            tmp.replace(out)
        finally:
            tmp.unlink(missing_ok=True)
        written.append(out)
    return written
