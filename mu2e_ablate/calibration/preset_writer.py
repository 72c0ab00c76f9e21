"""The fitted preset as a YAML file of the config tree: every key of ``SimConfig``, none
inherited, so the file alone is the simulator, and a header that says where it came from
(the source files and their sha256, the command) and how well it fits (chi^2, every
matched statistic measured and fitted, and the judgement against the fit's own null: its
p-value, its verdict and the statistics farthest off, ``calibration.judge``).

Text from outside (the files' names, the command line, the base preset's name, the
optimiser's message) stays text: each header line is one comment, its characters that
could end it escaped (``spill_file.comment_text``), so a file named ``a\nname: x`` neither
breaks the preset nor sets a key."""

from __future__ import annotations

import dataclasses
import re
import shlex
from collections.abc import Sequence
from typing import Any

from mu2e_ablate.calibration.fit import CalibrationFit, model_lines
from mu2e_ablate.calibration.judge import Judgement
from mu2e_ablate.calibration.spill_file import MeasuredSpill, comment_text
from mu2e_ablate.config.schema import SimConfig

HEADER = "# mu2e-ablate calibrate:"
"""First line of a preset this module wrote (``calibrate`` replaces only such a file)."""
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]*")
"""A preset name: letters, digits, ``_`` and ``-`` (no path, nothing Hydra would parse)."""


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        text = f"{value:.6g}"
        mantissa, _, exponent = text.partition("e")
        if "." not in mantissa and "inf" not in mantissa and "nan" not in mantissa:
            mantissa += ".0"  # YAML reads 1e-05 as a string, 1.0e-05 as a float
        return mantissa + ("e" + exponent if exponent else "")
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    return str(value)


def resonator_override(sim: SimConfig) -> str:
    """The override that puts the resonator rows' bank on this machine's lines
    (``state.resonator_hz=[...]`` [Hz]): the state presets sit at the mains harmonics, which a
    fitted machine need not have; empty when the fit found no line."""
    if not sim.ripple_hz:
        return ""
    return "state.resonator_hz=[" + ",".join(_value(float(f)) for f in sim.ripple_hz) + "]"


def _verdict(judgement: Judgement) -> str:
    """The first line's words on the judgement: the p-value, and a poor fit said so."""
    if judgement.passed:
        return f", p = {judgement.p_value:.3g}"
    return (
        f", POOR FIT written with --accept-poor-fit: p = {judgement.p_value:.3g} below "
        f"{judgement.threshold:g}"
    )


def preset_text(
    name: str,
    sim: SimConfig,
    fit: CalibrationFit,
    sources: Sequence[MeasuredSpill],
    command: str,
    base_name: str,
    judgement: Judgement | None = None,
) -> str:
    """The whole file; ``judgement``: the fit judged against its own null
    (``calibration.judge``), its p-value and verdict in the first line and its own line."""
    fitted = {k.key.split("[")[0]: k for k in fit.keys if not k.note}
    override = resonator_override(sim)
    lines = [
        f"{HEADER} {name}, fitted to {len(sources)} unregulated spill(s) "
        f"({'converged' if fit.converged else 'NOT converged: ' + fit.message}"
        + ("" if judgement is None else _verdict(judgement))
        + ")",
        *([] if judgement is None else [f"# {judgement.line()}"]),
        f"# command: {command}",
        "# sources (sha256):",
        *(f"#   {s.sha256}  {s.path}" for s in sources),
        f"# keys not fitted are the base preset's ({base_name}); the method: docs/calibration.md",
        f"# fit: chi2 {fit.chi2:.2f} for {fit.dof} degrees of freedom, {fit.evaluations} "
        f"simulations of {fit.simulated_rate.shape[0]} spills, {fit.seconds:.0f} s",
        "# residuals (statistic: measured, fitted, (fitted - measured) / standard error):",
        *(f"#   {r.name}: {r.measured:.4g}, {r.fitted:.4g}, {r.pull:+.2f}" for r in fit.residuals),
        "# envelope, not fitted (the ramp keys stay the base preset's): relative slope of "
        f"the rate over the spill, measured {float(fit.measured.envelope_slope.mean()):+.3f}, "
        f"fitted {float(fit.fitted_statistics.envelope_slope.mean()):+.3f}",
        *(f"# {line}" for line in model_lines(fit)),
        "# harmonics absent (removing each cost less than the line threshold): "
        + (", ".join(f"{f:g}" for f in fit.lines_dropped) + " Hz" if fit.lines_dropped else "none"),
        "# the resonator rows on this machine's lines: "
        + (
            f"{shlex.quote(override)} (the state presets sit at the mains harmonics; "
            "docs/calibration.md, the study on a fitted machine)"
            if override
            else "no line found, nothing for a resonator to take"
        ),
        "# fixed at the base preset's values:",
        *(f"#   {key}: {reason}" for key, reason in fit.fixed.items()),
    ]
    lines = [comment_text(line) for line in lines]  # each a comment: see the module docstring
    for field in dataclasses.fields(SimConfig):
        value = name if field.name == "name" else getattr(sim, field.name)
        comment = ""
        if field.name in fitted:
            if field.name == "ripple_tune":
                errors = [k.uncertainty for k in fit.keys if k.key.startswith("ripple_tune[")]
                shown = ", ".join("?" if e is None else f"{e:.2g}" for e in errors)
                comment = f"  # fitted, +- [{shown}]"
            else:
                error = fitted[field.name].uncertainty
                comment = "  # fitted" + ("" if error is None else f", +- {error:.2g}")
        elif field.name == "ripple_hz":
            comment = "  # the harmonics found present"
        elif field.name == "n_steps":
            comment = "  # the spills' length in control steps"
        lines.append(f"{field.name}: {_value(value)}{comment}")
    return "\n".join(lines) + "\n"
