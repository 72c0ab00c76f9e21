"""``mu2e-ablate spills [overrides] --out FILE [--spills N] [--setting S] [--controller
noise|pid]``: spills out of the simulator, in the spill-file format ``calibrate`` reads.

Each spill is the rate the spill monitor reports per control bin (monitor noise included),
in units of the nominal rate, with its identity in the file's comments. Spill i is the
held-out spill 0 of setting seed i (spills of distinct settings: a sample of the preset's
distribution, as a record of many days of a machine would be), or with ``--setting S`` the
held-out spills 0..N-1 of setting S. ``--controller pid`` regulates them with the run's
tuned PID (tuned first when its gains file is missing). One spill goes to FILE; several to
FILE's name with ``_000``, ``_001``, ... before its suffix, all written as one unit.
"""

from __future__ import annotations

import shlex
from pathlib import Path

from mu2e_ablate.calibration.spill_file import spill_text
from mu2e_ablate.errors import SpillFileError
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose

USAGE = "spills [overrides] --out FILE [--spills N] [--setting S] [--controller noise|pid]"
CONTROLLERS = ("noise", "pid")


def _parse(args: list[str]) -> tuple[list[str], dict[str, str]]:
    overrides: list[str] = []
    values: dict[str, str] = {}
    i = 0
    while i < len(args):
        arg = args[i]
        flag, eq, inline = arg.partition("=") if arg.startswith("--") else (arg, "", "")
        if flag in ("--out", "--spills", "--setting", "--controller"):
            if not eq and i + 1 >= len(args):
                raise SpillFileError(f"spills: {flag} needs a value: accepted {USAGE}")
            if not eq:
                i += 1
            values[flag] = inline if eq else args[i]
        elif arg.startswith("-"):
            raise SpillFileError(f"spills: unknown option {arg!r}: accepted {USAGE}")
        elif "=" in arg:
            overrides.append(arg)
        else:
            raise SpillFileError(
                f"spills: {arg!r} is no key=value override or option: accepted {USAGE}"
            )
        i += 1
    return overrides, values


def _count(values: dict[str, str], flag: str, default: int, least: int) -> int:
    raw = values.get(flag)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = least - 1
    if value < least:
        raise SpillFileError(f"spills: {flag} {raw!r} is invalid: accepted an integer >= {least}")
    return value


def output_paths(out: Path, n: int) -> list[Path]:
    if n == 1:
        return [out]
    return [out.with_name(f"{out.stem}_{i:03d}{out.suffix}") for i in range(n)]


def spills_command(args: list[str]) -> int:
    """The command (see the module docstring); returns the exit code."""
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.controllers.gains import tuned_gains
    from mu2e_ablate.controllers.pid import PidController
    from mu2e_ablate.task.closed_loop import unregulated
    from mu2e_ablate.task.evaluate import simulate
    from mu2e_ablate.util.atomic import write_files_atomic

    overrides, values = _parse(args)
    if "--out" not in values or not values["--out"]:
        raise SpillFileError(f"spills needs --out FILE: accepted {USAGE}")
    out = Path(values["--out"])
    if out.is_dir():
        raise SpillFileError(f"spills: --out {out} is a directory: accepted a file path")
    if not out.parent.is_dir():
        raise SpillFileError(f"spills: no directory {out.parent} to write {out.name} into")
    n = _count(values, "--spills", 1, 1)
    controller_name = values.get("--controller", "noise")
    if controller_name not in CONTROLLERS:
        raise SpillFileError(
            f"spills: --controller {controller_name!r} is invalid: accepted {', '.join(CONTROLLERS)}"
        )
    run = compose_run(overrides)[1]
    if "--setting" in values:
        setting = _count(values, "--setting", 0, 0)
        episodes = [Episode(setting, Purpose.EVAL, i) for i in range(n)]
    else:
        episodes = [Episode(i, Purpose.EVAL, 0) for i in range(n)]
    controller = unregulated if controller_name == "noise" else PidController(tuned_gains(run))
    trace = simulate(run.sim, episodes, controller)
    observed = trace.observed.double().numpy()
    command = "mu2e-ablate spills " + " ".join(shlex.quote(a) for a in args)
    files = {}
    for path, episode, rate in zip(output_paths(out, n), episodes, observed):
        header = [
            f"mu2e-ablate spills: sim={run.sim.name} controller={controller_name} "
            f"setting_seed={episode.setting_seed} purpose={episode.purpose.name.lower()} "
            f"episode={episode.index}",
            f"command: {command}",
            f"time_ms: start of each {run.sim.step_ms:g} ms bin; rate: the spill rate the "
            "monitor reports in it [nominal rate]",
        ]
        files[path] = spill_text(rate, run.sim.step_ms, header)
    write_files_atomic(files)
    shown = (
        str(out)
        if n == 1
        else f"{n} files {output_paths(out, n)[0].name} .. {output_paths(out, n)[-1].name} in {out.parent}"
    )
    print(f"wrote {shown} ({run.sim.name}, {controller_name})")
    return 0
