"""``mu2e-ablate spills [overrides] --out FILE [--spills N] [--setting S] [--controller
noise|pid|agent --record RUN_DIR]``: spills out of the simulator, in the spill-file format
``calibrate`` reads.

Each spill is the rate the spill monitor reports per control bin (monitor noise included),
in units of the nominal rate, with its identity in the file's comments. Spill i is the
held-out spill 0 of setting seed i (spills of distinct settings: a sample of the preset's
distribution, as a record of many days of a machine would be), or with ``--setting S`` the
held-out spills 0..N-1 of setting S. ``--controller pid`` regulates them with the run's
tuned PID (tuned first when its gains file is missing); ``--controller agent --record
RUN_DIR`` with the trained actor of a done run record (``results/runs/<run_id>``: its
model, features and resonators), on the record's own simulator unless a ``sim`` override is
given. One spill goes to FILE; several to
FILE's name with ``_000``, ``_001``, ... before its suffix, all written as one unit.
``--spills`` is at most ``MAX_SPILLS`` (1000) and ``MAX_SAMPLES`` simulated samples,
``--setting`` a seed in [0, 2**32 - 1] as ``seed=`` is.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

from mu2e_ablate.calibration.spill_file import spill_text
from mu2e_ablate.config.bounds import MAX_SEED, shown
from mu2e_ablate.errors import SpillFileError
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose

USAGE = (
    "spills [overrides] --out FILE [--spills N] [--setting S] "
    "[--controller noise|pid|agent --record RUN_DIR]"
)
CONTROLLERS = ("noise", "pid", "agent")
MAX_SPILLS = 1000
"""Most spills one call writes: the files are named ``_000`` .. ``_999``, so that their
names sort in the order of their settings."""
MAX_SAMPLES = 2**25
"""Most samples one call simulates (spills x (sim.n_steps x sim.substeps + 1) tune
samples of the reduced model, spills x sim.tracking_particles particles of the tracking
one): measured, about 40 bytes a sample (1000 spills of the mu2e preset, 4.3e6 samples,
peak at 640 MB of which 470 MB are the imports), so 1.3 GB more at this bound."""


def _parse(args: list[str]) -> tuple[list[str], dict[str, str]]:
    overrides: list[str] = []
    values: dict[str, str] = {}
    i = 0
    while i < len(args):
        arg = args[i]
        flag, eq, inline = arg.partition("=") if arg.startswith("--") else (arg, "", "")
        if flag in ("--out", "--spills", "--setting", "--controller", "--record"):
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


def _count(values: dict[str, str], flag: str, default: int, least: int, most: int, why: str) -> int:
    """The integer option ``flag`` in [``least``, ``most``] (``why`` says what the upper
    end is), else ``default`` when it is not given."""
    raw = values.get(flag)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:  # a word, a fraction, a number of more digits than int() reads
        value = least - 1
    if not least <= value <= most:
        raise SpillFileError(
            f"spills: {flag} {shown(raw)!r} is invalid: accepted an integer in "
            f"[{least}, {most}] ({why})"
        )
    return value


def check_samples(sim: Any, n: int) -> None:
    """``n`` spills of ``sim`` are at most ``MAX_SAMPLES`` samples (memory bounded)."""
    if sim.backend == "tracking":
        samples, what = n * sim.tracking_particles, "sim.tracking_particles"
    else:
        samples = n * (sim.n_steps * sim.substeps + 1)
        what = "(sim.n_steps x sim.substeps + 1)"
    if samples > MAX_SAMPLES:
        raise SpillFileError(
            f"spills: {n} spills x {what} = {samples:.3g} samples: accepted at most "
            f"{MAX_SAMPLES:.3g} (memory: the simulated batch holds arrays of that size); "
            "fewer --spills, or a shorter or coarser sim"
        )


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

    if any(a in ("-h", "--help") for a in args):
        print(f"usage: mu2e-ablate {USAGE}\n{__doc__}")
        return 0
    overrides, values = _parse(args)
    if "--out" not in values or not values["--out"]:
        raise SpillFileError(f"spills needs --out FILE: accepted {USAGE}")
    out = Path(values["--out"])
    if out.is_dir():
        raise SpillFileError(f"spills: --out {out} is a directory: accepted a file path")
    if not out.parent.is_dir():
        raise SpillFileError(f"spills: no directory {out.parent} to write {out.name} into")
    n = _count(values, "--spills", 1, 1, MAX_SPILLS, "the files' names _000 .. _999")
    setting = _count(values, "--setting", 0, 0, MAX_SEED, "numpy's seed range, as seed=")
    controller_name = values.get("--controller", "noise")
    if controller_name not in CONTROLLERS:
        raise SpillFileError(
            f"spills: --controller {controller_name!r} is invalid: accepted {', '.join(CONTROLLERS)}"
        )
    run = compose_run(overrides)[1]
    sim = run.sim
    check_samples(sim, n)  # before a PID is tuned or an agent loaded
    if controller_name == "agent":
        sim, controller = _agent(
            values, run, any(o.lstrip("+~").startswith("sim") for o in overrides)
        )
    elif "--record" in values:
        raise SpillFileError("spills: --record reads an agent: accepted with --controller agent")
    elif controller_name == "pid":
        controller = PidController(tuned_gains(run))
    else:
        controller = unregulated
    check_samples(sim, n)  # the record's own simulator
    if "--setting" in values:
        episodes = [Episode(setting, Purpose.EVAL, i) for i in range(n)]
    else:
        episodes = [Episode(i, Purpose.EVAL, 0) for i in range(n)]
    trace = simulate(sim, episodes, controller)
    observed = trace.observed.double().numpy()
    command = "mu2e-ablate spills " + " ".join(shlex.quote(a) for a in args)
    files = {}
    for path, episode, rate in zip(output_paths(out, n), episodes, observed):
        header = [
            f"mu2e-ablate spills: sim={sim.name} controller={controller_name} "
            f"setting_seed={episode.setting_seed} purpose={episode.purpose.name.lower()} "
            f"episode={episode.index}",
            f"command: {command}",
            f"time_ms: start of each {sim.step_ms:g} ms bin; rate: the spill rate the "
            "monitor reports in it [nominal rate]",
        ]
        files[path] = spill_text(rate, sim.step_ms, header)
    write_files_atomic(files)
    shown = (
        str(out)
        if n == 1
        else f"{n} files {output_paths(out, n)[0].name} .. {output_paths(out, n)[-1].name} in {out.parent}"
    )
    print(f"wrote {shown} ({sim.name}, {controller_name})")
    return 0


def _agent(values: dict[str, str], run: Any, sim_given: bool) -> tuple[Any, Any]:
    """(simulator, controller) of ``--record RUN_DIR``'s trained actor."""
    from mu2e_ablate.agents.algorithms import load_agent
    from mu2e_ablate.agents.controller import PolicyController
    from mu2e_ablate.config.schema import SimConfig, StateConfig
    from mu2e_ablate.experiment.records import read_record
    from mu2e_ablate.task.features import resonator_bank

    if not values.get("--record"):
        raise SpillFileError(
            "spills: --controller agent needs --record RUN_DIR: accepted a run "
            "directory holding record.json and model.zip (results/runs/<run_id>)"
        )
    directory = Path(values["--record"])
    record_path, model = directory / "record.json", directory / "model.zip"
    if not record_path.is_file() or not model.is_file():
        raise SpillFileError(
            f"spills: {directory} holds no record.json and model.zip: accepted a run directory "
            "of a done run (results/runs/<run_id>)"
        )
    record = read_record(record_path)  # a done record's keys checked there
    if record.get("status") != "done":
        raise SpillFileError(
            f"spills: {record_path} is no done run (status {record.get('status')!r}): accepted "
            "the directory of a done run; rerun its sweep to finish it"
        )
    sim = run.sim if sim_given else SimConfig(**record["config"]["sim"])
    state = StateConfig(**record["config"]["state"])
    policy = load_agent(
        {"algo": record["algo"], "backend": record.get("backend", "sb3")}, model
    ).policy
    return sim, PolicyController(policy, record["features"], resonator_bank(state, sim))
