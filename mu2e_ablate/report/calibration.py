"""The report of a calibration: its table of fitted keys and its figure.

``calibration_figure``: the measured and the fitted spectrum (mean periodogram of the
normalised spills) with the harmonics found present marked, the band shares side by side,
and a measured spill with a fitted one overlaid, its title with the judgement's p-value.
``calibration_table``: every key of the fit, its value, its 1-sigma uncertainty where the fit
gives one, or why it was not fitted; then, with a judgement (``calibration.judge``), a row
``judgement p-value`` (its status the verdict, ``good`` or ``poor (accepted)``, its note the
threshold, the chi^2 against its null and the worst statistics).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from mu2e_ablate.calibration.fit import CalibrationFit
from mu2e_ablate.calibration.judge import Judgement
from mu2e_ablate.calibration.spectrum import band_names, normalised


def calibration_table(fit: CalibrationFit, judgement: Judgement | None = None) -> pd.DataFrame:
    """One row per key: key, value, uncertainty (empty where none), unit, status, note; and
    the judgement's row last (see the module docstring)."""
    table = pd.DataFrame(
        {
            "key": [k.key for k in fit.keys],
            "value": [k.value for k in fit.keys],
            "uncertainty": [np.nan if k.uncertainty is None else k.uncertainty for k in fit.keys],
            "unit": [k.unit for k in fit.keys],
            "status": ["fixed" if k.note else "fitted" for k in fit.keys],
            "note": [k.note.removeprefix("fixed: ") for k in fit.keys],
        }
    )
    if judgement is None:
        return table
    row = {
        "key": "judgement p-value",
        "value": judgement.p_value,
        "uncertainty": np.nan,
        "unit": "",
        "status": judgement.verdict if judgement.passed else "poor (accepted)",
        "note": f"threshold {judgement.threshold:g}; {judgement.null_text()}; worst "
        f"statistics: {judgement.worst_text()}",
    }
    return pd.concat([table, pd.DataFrame([row])], ignore_index=True)


def _mean_periodogram(rate: np.ndarray, fit: CalibrationFit) -> np.ndarray:
    x = normalised(rate, fit.analyser.fill_bins)
    return fit.analyser.periodogram(x).mean(axis=0)


def calibration_figure(
    fit: CalibrationFit, name: str, judgement: Judgement | None = None
) -> Figure:
    """The three panels of the module docstring, drawn, not saved."""
    fig = Figure(figsize=(9, 8.4))
    ax_psd, ax_shares, ax_spill = fig.subplots(3, 1, gridspec_kw={"height_ratios": [3, 2, 2.4]})
    freqs = fit.analyser.freqs_hz
    keep = freqs > 0
    measured = _mean_periodogram(fit.measured_rate, fit)
    fitted = _mean_periodogram(fit.simulated_rate, fit)
    n_spills = fit.measured_rate.shape[0]
    ax_psd.semilogy(
        freqs[keep], measured[keep], color="k", lw=1.2, label=f"measured ({n_spills} spill(s))"
    )
    ax_psd.semilogy(
        freqs[keep],
        fitted[keep],
        color="tab:red",
        lw=1.2,
        label=f"fitted ({fit.simulated_rate.shape[0]} simulated spills)",
    )
    for i, f in enumerate(fit.sim.ripple_hz):
        ax_psd.axvline(
            f, color="tab:blue", lw=0.8, ls=":", label="harmonics present" if i == 0 else None
        )
    ax_psd.set_xscale("log")
    ax_psd.set_xlim(freqs[keep][0], freqs[-1])
    ax_psd.set_xlabel("frequency [Hz]")
    ax_psd.set_ylabel("mean periodogram of x\n[nominal rate$^2$ per bin]")
    ax_psd.set_title(
        f"calibration {name}: chi2 {fit.chi2:.1f} for {fit.dof} dof"
        + ("" if fit.converged else " (NOT converged)")
        + (
            ""
            if judgement is None
            else f", p = {judgement.p_value:.3g}" + ("" if judgement.passed else " (POOR FIT)")
        )
    )
    ax_psd.legend(fontsize=8, frameon=False, loc="lower left")

    shares = [r for r in fit.residuals if r.name.startswith("band share")]
    positions = np.arange(len(shares))
    ax_shares.bar(positions - 0.2, [r.measured for r in shares], 0.4, color="0.3", label="measured")
    ax_shares.bar(positions + 0.2, [r.fitted for r in shares], 0.4, color="tab:red", label="fitted")
    ax_shares.set_xticks(positions, band_names())
    ax_shares.set_ylabel("share of variance")
    sdf = fit.residual("median SDF")
    ax_shares.set_title(
        f"median SDF: measured {sdf.measured:.3f}, fitted {sdf.fitted:.3f}", fontsize=10
    )
    ax_shares.legend(fontsize=8, frameon=False)

    step_ms = fit.sim.step_ms
    fill = fit.analyser.fill_bins
    for rate, colour, label in (
        (fit.measured_rate[0], "k", "measured (first file)"),
        (fit.simulated_rate[0], "tab:red", "fitted (one simulated spill)"),
    ):
        x = np.asarray(rate, dtype=float) / np.mean(rate[fill:])
        t_ms = (np.arange(x.size) + 0.5) * step_ms
        score = 1.0 / (1.0 + np.var(x[fill:] / np.mean(x[fill:])))
        ax_spill.plot(t_ms, x, color=colour, lw=0.9, label=f"{label}, SDF {score:.3f}")
    ax_spill.axhline(1.0, color="k", lw=0.6, ls=":")
    ax_spill.set_xlabel("time in spill [ms]")
    ax_spill.set_ylabel("spill rate / mean")
    ax_spill.legend(fontsize=8, frameon=False, loc="upper right")
    fig.tight_layout()
    return fig
