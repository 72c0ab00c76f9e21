"""``mu2e-ablate calibrate FILE... [--name NAME] [options] [overrides]``: fit the simulator's
disturbance to measured unregulated spills, write the fitted preset and its report.

The preset goes to ``<conf dir>/sim/NAME.yaml``, the project's own conf dir
(``$MU2E_CONF_DIR``, else ``./conf``, made when missing), where the search path finds it:
``sim=NAME`` then selects it in every command. The report goes under ``results_dir``:
``figures/calibration/NAME.png`` (and .pdf) and ``tables/calibration/NAME.csv``. Every input
is checked, the fit done and the report drawn before the first file is written, so a
refusal writes nothing. The overrides (``sim=BASE`` and ``sim.*``, ``results_dir=``) choose
the base preset whose other keys the fitted preset keeps. ``--bins N`` keeps the spills'
first N control bins (the fitted preset's ``n_steps``); ``--one-setting`` says the spills are
of one machine setting, so their spread is the spill-to-spill jitter, which is then
estimated. The fit is judged against its own null distribution (``calibration.judge``: the
fitted machine simulated as many spills as measured, many times): below the threshold the
command refuses, writing nothing, unless ``--accept-poor-fit``. Every numeric option has a
range (``_RANGES``; the harmonics stay below the loop's Nyquist frequency) and the fit's
simulated batch a size (``MAX_FIT_SAMPLES``), the files the bounds of
``calibration.spill_file``. The input format and the method: docs/calibration.md.
"""

from __future__ import annotations

import math
import os
import shlex
import stat
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from mu2e_ablate.calibration.fit import CalibrationFit, FitOptions, calibrate, model_lines
from mu2e_ablate.calibration.judge import MIN_REPLICATES, Judgement, judge_fit
from mu2e_ablate.calibration.preset_writer import (
    HEADER,
    NAME_PATTERN,
    preset_text,
    resonator_override,
)
from mu2e_ablate.calibration.spill_file import (
    SpillFormat,
    check_harmonics_seen,
    printable,
    read_spills,
)
from mu2e_ablate.config.paths import CONF_DIR, user_conf_dir
from mu2e_ablate.errors import SpillFileError

USAGE = (
    "calibrate FILE... [--name NAME] [--force] [--time-unit ms|s|us] [--time-column N] "
    "[--value-column N] [--quantity counts|rate] [--bin-ms W] [--mains-hz F] [--mains-search R] [--judge-replicates R] "
    "[--max-harmonic N] "
    "[--sim-spills N] [--max-evaluations N] [--bins N] [--one-setting] [--accept-unconverged] "
    "[--accept-poor-fit] [overrides]"
)

_VALUE_FLAGS = {
    "--name": str,
    "--time-unit": str,
    "--time-column": int,
    "--value-column": int,
    "--quantity": str,
    "--bin-ms": float,
    "--mains-hz": float,
    "--mains-search": float,
    "--max-harmonic": int,
    "--sim-spills": int,
    "--max-evaluations": int,
    "--bins": int,
    "--judge-replicates": int,
}
_SWITCHES = ("--force", "--accept-unconverged", "--accept-poor-fit", "--one-setting")

MAX_HARMONICS = 64
"""Most candidate harmonics (``--max-harmonic``): each is a fitted key, which costs one
simulation of the batch per Jacobian (64 x 60 Hz = 3.84 kHz; they must also stay below the
loop's Nyquist frequency)."""
MAX_FIT_SAMPLES = 2**22
"""Most tune samples of the fit's simulated batch (``--sim-spills`` x (bins x
``sim.substeps`` + 1)): the sampler keeps up to 65 noise tables of the batch, 65 x 8 bytes
a sample, 2.2 GB at this bound; the default batch is 256 x 4,301 = 1.1e6."""
_RANGES: dict[str, tuple[float, float, str]] = {
    "--mains-hz": (10.0, 1000.0, "[Hz] (the lines' fundamental: 50 or 60 Hz mains)"),
    "--mains-search": (
        0.0,
        0.05,
        "(relative half-width of the mains search; 0: --mains-hz as given)",
    ),
    "--max-harmonic": (1, MAX_HARMONICS, "(each harmonic is a fitted key)"),
    "--sim-spills": (16, 4096, "(the fit's simulated batch; 16: a spread to match)"),
    "--max-evaluations": (1, 10_000, "(least-squares steps per stage)"),
    "--judge-replicates": (
        MIN_REPLICATES,
        9_999,
        "(the judgement's null samples; default 999 up to 65 spills: p in steps of 1/(R+1))",
    ),
}
"""Range of each numeric fit option, ends included, and why."""


@dataclass
class CalibrateRequest:
    """What the command line asks for."""

    files: list[Path] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)
    values: dict[str, Any] = field(default_factory=dict)
    switches: set[str] = field(default_factory=set)


def parse_args(args: list[str]) -> CalibrateRequest:
    request = CalibrateRequest()
    i = 0
    while i < len(args):
        arg = args[i]
        flag, eq, inline = arg.partition("=") if arg.startswith("--") else (arg, "", "")
        if flag in _VALUE_FLAGS:
            if eq:
                raw = inline
            elif i + 1 < len(args):
                i += 1
                raw = args[i]
            else:
                raise SpillFileError(f"calibrate: {flag} needs a value: accepted {USAGE}")
            try:
                request.values[flag] = _VALUE_FLAGS[flag](raw)
            except ValueError:
                kind = {int: "an integer", float: "a number"}.get(_VALUE_FLAGS[flag], "a word")
                raise SpillFileError(
                    f"calibrate: {flag} {raw!r} is invalid: accepted {kind}"
                ) from None
        elif flag in _SWITCHES and not eq:
            request.switches.add(flag)
        elif arg.startswith("-"):
            raise SpillFileError(f"calibrate: unknown option {arg!r}: accepted {USAGE}")
        elif "=" in arg:
            request.overrides.append(arg)
        else:
            request.files.append(Path(arg))
        i += 1
    if not request.files:
        raise SpillFileError(f"calibrate needs at least one spill file: accepted {USAGE}")
    return request


def preset_name(request: CalibrateRequest) -> str:
    """``--name``, else the first file's name without its suffix, checked."""
    raw = request.values.get("--name")
    name = str(raw) if raw is not None else request.files[0].stem.lower()
    if raw is None:
        name = "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "calibrated"
    if "/" in name or "\\" in name or name in (".", ".."):
        raise SpillFileError(
            f"calibrate: --name {name!r} holds a path: accepted a bare preset name "
            "(letters, digits, _ and -); the preset goes to <conf dir>/sim/NAME.yaml"
        )
    if not NAME_PATTERN.fullmatch(name):
        raise SpillFileError(
            f"calibrate: --name {name!r} is invalid: accepted letters, digits, _ and - "
            "(not starting with -)"
        )
    return name


def preset_path(name: str, force: bool) -> Path:
    """Where the preset goes; refuses to shadow a package preset or to replace a file that
    ``calibrate`` did not write, unless ``force``."""
    conf = user_conf_dir() or Path.cwd() / "conf"
    path = conf / "sim" / f"{name}.yaml"
    if (CONF_DIR / "sim" / f"{name}.yaml").is_file() and not force:
        raise SpillFileError(
            f"calibrate: --name {name} would shadow the package preset sim={name} "
            f"({CONF_DIR / 'sim' / (name + '.yaml')}) in every command: accepted another name, "
            "or --force to shadow it"
        )
    if os.path.lexists(path) and not force and not _written_by_calibrate(path):
        raise SpillFileError(
            f"calibrate: {printable(path)} exists and was not written by calibrate: accepted "
            "another --name, or --force to replace it"
        )
    return path


def _written_by_calibrate(path: Path) -> bool:
    """``path`` is a regular file whose first bytes are ``HEADER``: read without blocking (a
    FIFO or a device in its place is no preset this command wrote) and no further."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:  # a dangling link, no permission: not ours to replace either
        return False
    with os.fdopen(descriptor, "rb") as handle:
        return handle.read(len(HEADER.encode())) == HEADER.encode()


def fit_options(request: CalibrateRequest, step_ms: float) -> FitOptions:
    """The fit's settings from the command line, each within its range (``_RANGES``), the
    candidate harmonics below the Nyquist frequency of the control step ``step_ms`` [ms]."""
    options = FitOptions()
    mapping = {
        "--mains-hz": "mains_hz",
        "--mains-search": "mains_search",
        "--max-harmonic": "max_harmonic",
        "--sim-spills": "sim_spills",
        "--max-evaluations": "max_evaluations",
    }
    changes = {key: request.values[flag] for flag, key in mapping.items() if flag in request.values}
    for flag in [*mapping, "--judge-replicates"]:
        value = request.values.get(flag)
        lo, hi, why = _RANGES[flag]
        if value is not None and not lo <= value <= hi:  # nan fails too
            raise SpillFileError(
                f"calibrate: {flag} {value} is invalid: accepted a value in [{lo:g}, {hi:g}] {why}"
            )
    nyquist = 0.5e3 / step_ms
    mains = changes.get("mains_hz", options.mains_hz)
    highest = changes.get("max_harmonic", options.max_harmonic)
    if mains * highest >= nyquist:
        raise SpillFileError(
            f"calibrate: --max-harmonic {highest} of --mains-hz {mains:g} is invalid: accepted "
            f"harmonics below the loop's Nyquist frequency {nyquist:g} Hz (--max-harmonic up to "
            f"{math.ceil(nyquist / mains) - 1})"
        )
    if "--one-setting" in request.switches:
        changes["one_setting"] = True
    if "sim_spills" in changes:
        changes["detection_spills"] = max(changes["sim_spills"] // 2, 16)
    return replace(options, **changes)


def check_fit_size(options: FitOptions, n_bins: int, substeps: int, n_spills: int) -> None:
    """The fit's simulated batches fit in memory (``MAX_FIT_SAMPLES``): the batch of
    ``options.sim_spills`` and, with ``--one-setting``, the jitter's settings of ``n_spills``
    each, each spill ``n_bins * substeps + 1`` samples."""
    per_spill = n_bins * substeps + 1
    batch = max(options.sim_spills, n_spills if options.one_setting else 0)
    if batch * per_spill > MAX_FIT_SAMPLES:
        raise SpillFileError(
            f"calibrate: a simulated batch of {batch} spills of {n_bins} bins x sim.substeps="
            f"{substeps} is {batch * per_spill:.3g} samples: accepted at most "
            f"{MAX_FIT_SAMPLES:.3g} (memory: the fit keeps 65 noise tables of its batch); "
            "fewer --sim-spills, --bins or sim.substeps"
        )


def spill_format(request: CalibrateRequest) -> SpillFormat:
    return SpillFormat(
        time_unit=request.values.get("--time-unit", "ms"),
        time_column=request.values.get("--time-column", 1),
        value_column=request.values.get("--value-column"),
        quantity=request.values.get("--quantity", "counts"),
        bin_ms=request.values.get("--bin-ms"),
    )


def command_line(args: list[str]) -> str:
    return "mu2e-ablate calibrate " + " ".join(shlex.quote(a) for a in args)


def calibrate_command(args: list[str]) -> int:
    """The command (see the module docstring); returns the exit code."""
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.experiment.records import check_results_dir
    from mu2e_ablate.report.calibration import calibration_figure, calibration_table
    from mu2e_ablate.report.spills import save_figure
    from mu2e_ablate.util.atomic import write_text_atomic
    from mu2e_ablate.util.progress import Progress

    if any(a in ("-h", "--help") for a in args):
        print(f"usage: mu2e-ablate {USAGE}\n{__doc__}")
        return 0
    request = parse_args(args)
    name = preset_name(request)
    path = preset_path(name, "--force" in request.switches)
    fmt = spill_format(request)
    run = compose_run(request.overrides)[1]
    results_dir = Path(run.results_dir)
    check_results_dir(results_dir)
    base = run.sim
    options = fit_options(request, base.step_ms)
    spills = read_spills(request.files, fmt, base.step_ms)
    check_harmonics_seen(spills[0], options.mains_hz, options.max_harmonic, options.mains_search)
    n_bins = spills[0].rate.size
    wanted = request.values.get("--bins")
    if wanted is not None:
        if not 0 < wanted <= n_bins:
            raise SpillFileError(
                f"{printable(spills[0].path)}: --bins {wanted} is invalid: accepted 1 .. {n_bins}, the "
                f"whole {base.step_ms:g} ms bins of the shortest spill"
            )
        spills = [replace(s, rate=s.rate[:wanted]) for s in spills]
        n_bins = wanted
    if n_bins <= base.fill_bins + 2:
        raise SpillFileError(
            f"{printable(spills[0].path)}: {n_bins} bins of {base.step_ms:g} ms: accepted more than "
            f"sim.fill_bins + 2 = {base.fill_bins + 2}"
        )
    check_fit_size(options, n_bins, base.substeps, len(spills))
    import numpy as np

    if "--one-setting" in request.switches and len(spills) < 3:
        raise SpillFileError(
            f"calibrate: --one-setting with {len(spills)} spill(s): accepted at least 3 spills "
            "of the setting (its jitter is their spread)"
        )
    rates = np.stack([s.rate for s in spills])
    base = replace(base, n_steps=n_bins, backend="reduced")
    # about 30 evaluations per fitted key over both stages: the bar's scale, not a limit
    progress = Progress(30 * (options.max_harmonic + 8), "calibrate")
    try:
        fit = calibrate(
            rates,
            base,
            options,
            log=lambda line: print(line, file=sys.stderr, flush=True),
            on_evaluation=progress.update,
            sampling=spills[0].sampling,
        )
    finally:
        progress.close()
    if not fit.converged and "--accept-unconverged" not in request.switches:
        raise SpillFileError(
            f"calibrate: the fit of {name} did not converge ({fit.message}) after "
            f"{fit.evaluations} simulations: chi2 {fit.chi2:.2f} for {fit.dof} degrees of "
            "freedom; nothing written: accepted a larger --max-evaluations, or "
            "--accept-unconverged to write it anyway"
        )
    judgement = _judged(fit, name, request)
    sim = replace(fit.sim, name=name)
    text = preset_text(
        name, sim, fit, spills, command_line(args), run.sim.name, judgement=judgement
    )
    table = calibration_table(fit, judgement)
    figure = calibration_figure(fit, name, judgement)
    write_text_atomic(path, text)
    csv = results_dir / "tables" / "calibration" / f"{name}.csv"
    write_text_atomic(csv, table.to_csv(index=False))
    figures = save_figure(figure, results_dir / "figures" / "calibration" / name)
    _print_summary(fit, name, judgement)
    print(f"wrote {path}, {csv} and {', '.join(str(f) for f in figures)}")
    print(f"use it with sim={name} (e.g. mu2e-ablate baseline sim={name})")
    override = resonator_override(sim)
    if override:
        print(f"the resonator rows on its lines: sim={name} {shlex.quote(override)}")
    return 0


def _judged(fit: CalibrationFit, name: str, request: CalibrateRequest) -> Judgement:
    """The fit judged against its own null (``calibration.judge``), its line on stderr;
    a poor fit refused (nothing written yet) unless ``--accept-poor-fit``."""
    judgement = judge_fit(
        fit,
        one_setting="--one-setting" in request.switches,
        replicates=request.values.get("--judge-replicates"),
    )
    print(judgement.line(), file=sys.stderr, flush=True)
    if not judgement.passed and "--accept-poor-fit" not in request.switches:
        raise SpillFileError(
            f"calibrate: the fit of {name} is poor: p = {judgement.p_value:.3g} below the "
            f"threshold {judgement.threshold:g} ({judgement.null_text()}); worst statistics: "
            f"{judgement.worst_text()}; nothing written: accepted spills the model can make "
            "(docs/calibration.md, is the fit good?; a mains off its nominal value: "
            "--mains-search 0.02), or --accept-poor-fit to write it anyway"
        )
    return judgement


def _print_summary(fit: CalibrationFit, name: str, judgement: Judgement) -> None:
    lines = ", ".join(f"{f:g} Hz {a:.3g}" for f, a in zip(fit.sim.ripple_hz, fit.sim.ripple_tune))
    sdf = fit.residual("median SDF")
    shares = [r for r in fit.residuals if r.name.startswith("band share")]
    print(
        f"{name}: {'converged' if fit.converged else 'NOT converged'}, p = "
        f"{judgement.p_value:.3g}{'' if judgement.passed else ' (POOR FIT, accepted)'}, "
        f"chi2 {fit.chi2:.2f} for "
        f"{fit.dof} dof, {fit.evaluations} simulations in {fit.seconds:.0f} s; lines {lines}; "
        f"noise rms {fit.sim.noise_tune_rms:.3g} tau {fit.sim.noise_tau_ms:.3g} ms; monitor "
        f"noise {fit.sim.monitor_noise:.3g}"
    )
    print(
        f"median SDF measured {sdf.measured:.3f}, fitted {sdf.fitted:.3f}; band shares measured "
        + "/".join(f"{r.measured:.2f}" for r in shares)
        + ", fitted "
        + "/".join(f"{r.fitted:.2f}" for r in shares)
    )
    for line in model_lines(fit):
        print(line)
