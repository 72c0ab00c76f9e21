"""The one command line: ``mu2e-ablate <command> [key=value ...]`` = ``python -m mu2e_ablate``.

Every command takes the same ``key=value`` overrides of the Hydra config tree in
``mu2e_ablate/conf``; they are validated before any work starts. ``run`` is the default
command, so ``mu2e-ablate experiment=headline seed=3`` is one run and
``mu2e-ablate -m policy=pid,nn`` a multirun over setting seeds 0..8.

Exit codes: 0 done; 1 some runs of a sweep failed or are missing (rerun the same command
to retry them), or a run failed (its record says why); 2 bad input or an expected failure
(bad override, corrupt record or gains file, missing study, held lock, simulator
mismatch), with one line ``mu2e-ablate: error: ...`` and nothing changed; 130 interrupted.
"""

from __future__ import annotations

import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

EXIT_OK, EXIT_RUNS_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(ValueError):
    """A command line that names no known command; one-line message."""


@dataclass(frozen=True)
class Command:
    """One entry of the command registry."""

    name: str
    summary: str
    handler: Callable[[list[str]], int]


def _compose(args: Sequence[str]):
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.experiment.records import check_results_dir

    run = compose_run(list(args))[1]
    check_results_dir(Path(run.results_dir))
    return run


def _run(args: list[str]) -> int:
    """One run (or ``-m``: a multirun over seeds)."""
    from mu2e_ablate.config.compose import check_hydra_dirs

    if any(a in ("-m", "--multirun") for a in args):
        from mu2e_ablate.experiment.sweep import run_sweep

        overrides = [a for a in args if a not in ("-m", "--multirun")]
        check_hydra_dirs(overrides, multirun=True)
        return run_sweep(overrides).code
    from mu2e_ablate.experiment.records import record_state

    record_state(_compose(args))  # validate first: one line and exit 2 on a bad override,
    # or on a run directory linked outside the results dir
    from mu2e_ablate.experiment.locks import lock_wait_s

    lock_wait_s()  # a bad $MU2E_LOCK_WAIT_S: one line before the PID is tuned
    check_hydra_dirs(args, multirun=False)
    from mu2e_ablate.experiment.app import launch  # the numerics: imported only for a run

    return launch(args, multirun=False)


def _sweep(args: list[str]) -> int:
    """``sweep NAME [overrides]``: run what is missing of ``sweeps/NAME.yaml``, then its
    table and figures."""
    from mu2e_ablate.config.compose import check_hydra_dirs
    from mu2e_ablate.experiment.sweep import run_named_sweep
    from mu2e_ablate.report.figures import write_figures
    from mu2e_ablate.report.table import write_tables

    if not args or "=" in args[0]:
        raise UsageError(
            "sweep needs a name: accepted a file name in sweeps/ (e.g. paper_table) or a .yaml path"
        )
    check_hydra_dirs(args[1:], multirun=True)
    outcome = run_named_sweep(args[0], args[1:])
    assert outcome.plan is not None and outcome.request is not None
    results_dir = Path(outcome.plan.runs[0].results_dir)
    write_tables(results_dir, outcome.request)
    write_figures(results_dir, outcome.request)
    return outcome.code


def _requested_table(args: list[str]):
    """The table ``[SWEEP] [overrides]`` or ``-m overrides`` asks for, and its results dir."""
    from mu2e_ablate.experiment.named_sweeps import requested_table
    from mu2e_ablate.experiment.records import check_results_dir

    request, results_dir = requested_table(args)
    check_results_dir(Path(results_dir))
    return request, results_dir


def _table(args: list[str]) -> int:
    from mu2e_ablate.report.table import write_tables

    request, results_dir = _requested_table(args)
    write_tables(results_dir, request)
    return EXIT_OK


def _figures(args: list[str]) -> int:
    from mu2e_ablate.report.figures import write_figures

    request, results_dir = _requested_table(args)
    write_figures(results_dir, request)  # every file read before the first figure is written
    return EXIT_OK


def _baseline(args: list[str]) -> int:
    from mu2e_ablate.report.baseline import write_baseline_report

    write_baseline_report(_compose(args))
    return EXIT_OK


def _tune_pid(args: list[str]) -> int:
    from mu2e_ablate.controllers.gains import gains_path, tune_and_write

    run = _compose(args)
    gains, meta = tune_and_write(run)
    print(
        f"PID gains K_P={gains.kp:.5g} K_I={gains.ki:.5g} K_D={gains.kd:.5g}: tuning-set SDF "
        f"{meta['tuning_sdf_start']:.4f} -> {meta['tuning_sdf']:.4f}; wrote {gains_path(run)}"
    )
    return EXIT_OK


def _optuna(args: list[str]) -> int:
    from mu2e_ablate.studies.optuna import optuna_command

    # ``target=`` is short for ``tune.target=``.
    args = [f"tune.{a}" if a.startswith("target=") else a for a in args]
    return optuna_command(_compose(args), [a for a in args if not a.startswith("tune.")])


def _validate(args: list[str]) -> int:
    from mu2e_ablate.report.validation import report_validation
    from mu2e_ablate.studies.validate import validate

    run = _compose(args)
    report_validation(run, *validate(run))
    return EXIT_OK


def _robustness(args: list[str]) -> int:
    from mu2e_ablate.experiment.record_sets import check_models
    from mu2e_ablate.report.robustness import write_robustness
    from mu2e_ablate.studies.robustness import score_robustness

    check_models(*reversed(_requested_table(args)))  # a truncated model.zip: one line, first
    scores = score_robustness(args)
    write_robustness(
        scores.results_dir, scores.request, scores.shifts, scores.subjects, scores.entries
    )
    return EXIT_OK


def _export(args: list[str]) -> int:
    from mu2e_ablate.studies.export import export

    export(args)
    return EXIT_OK


def _quantize(args: list[str]) -> int:
    from mu2e_ablate.report.quantization import write_quantization
    from mu2e_ablate.studies.quantize import score_quantization

    write_quantization(score_quantization(args))
    return EXIT_OK


def _first_line(path: Path) -> str:
    with path.open(errors="replace") as f:
        return f.readline().rstrip("\n")


def _reference(args: list[str]) -> int:
    """``reference [PATH]``: the configuration reference with the user's options beside the
    package's, to PATH (a new ``.md`` file, or a page this command wrote) or to standard
    output."""
    from mu2e_ablate.config.reference import TITLE, Tree, render, write

    if len(args) > 1 or (args and ("=" in args[0] or args[0].startswith("-"))):
        raise UsageError(
            "reference takes at most one argument, the .md file to write: accepted e.g. "
            f"'reference my_config.md', not {' '.join(args)!r}"
        )
    if not args:
        sys.stdout.write(render(Tree(user=True)))
        return EXIT_OK
    path = Path(args[0])
    if path.suffix != ".md" or path.is_dir():
        raise UsageError(f"reference: {path} is no .md file path: accepted e.g. my_config.md")
    if not path.parent.is_dir():
        raise UsageError(f"reference: no directory {path.parent} to write {path.name} into")
    if path.is_file() and _first_line(path) != TITLE:
        raise UsageError(
            f"reference: {path} exists and is no configuration reference: accepted a new path, "
            "or a page this command wrote (it is replaced)"
        )
    print(f"wrote {write(path, Tree(user=True))}")
    return EXIT_OK


def _calibrate(args: list[str]) -> int:
    from mu2e_ablate.studies.calibrate import calibrate_command

    return calibrate_command(args)


def _spills(args: list[str]) -> int:
    from mu2e_ablate.studies.spills import spills_command

    return spills_command(args)


def _bench(args: list[str]) -> int:
    from mu2e_ablate.studies.bench import run_bench

    run_bench(_compose(args))
    return EXIT_OK


COMMANDS: dict[str, Command] = {
    c.name: c
    for c in (
        Command(
            "run",
            "train and evaluate one run, write its record (the default; -m: a multirun)",
            _run,
        ),
        Command(
            "sweep",
            "sweep NAME: run what is missing of sweeps/NAME.yaml, then table and figures",
            _sweep,
        ),
        Command(
            "table",
            "table [SWEEP] [overrides] | table -m overrides: that sweep's rows (default paper_table) "
            "-> tables/ablation.{csv,tex,json} (tables/SWEEP.* for other sweeps)",
            _table,
        ),
        Command(
            "figures",
            "figures [SWEEP] [overrides]: the figures of that sweep's rows -> figures/ (figures/SWEEP/)",
            _figures,
        ),
        Command(
            "baseline", "noise vs tuned PID (and PID+R) on the setting seeds, no RL", _baseline
        ),
        Command("tune-pid", "gradient-tune the PID gains through the simulator -> pid/", _tune_pid),
        Command(
            "optuna", "Optuna study: target=pid (PID gains) or target=agent (RL settings)", _optuna
        ),
        Command(
            "robustness",
            "robustness [SWEEP] [overrides]: score that sweep's done records on shifted "
            "simulators (conf/shift/) -> tables/robustness.*, figures/robustness.png",
            _robustness,
        ),
        Command(
            "export",
            "export [SWEEP] [overrides] [--run ID]: each done record's controllers (agent, "
            "ceiling, PID, PID+R): linear ones as C99 fixed point checked bit for bit, MLPs as "
            "ONNX checked by onnxruntime; each one not written named -> exports/",
            _export,
        ),
        Command(
            "quantize",
            "quantize [SWEEP] [overrides]: the SDF each exported controller loses in fixed "
            "point, per word length (deploy.word_bits) -> tables/quantization.*",
            _quantize,
        ),
        Command("validate", "reduced model vs macro-particle tracking -> validation/", _validate),
        Command(
            "calibrate",
            "calibrate FILE... [--name NAME]: fit the sim keys to measured unregulated spills "
            "-> conf/sim/NAME.yaml, figures/ and tables/calibration/NAME.*",
            _calibrate,
        ),
        Command(
            "spills",
            "spills [overrides] --out FILE [--spills N] [--controller noise|pid|agent]: simulated "
            "spills in calibrate's file format",
            _spills,
        ),
        Command("bench", "performance benchmark -> bench/bench.json", _bench),
        Command(
            "reference",
            "reference [PATH]: every config key (type, default, accepted values, meaning), "
            "your options beside the package's -> PATH or standard output",
            _reference,
        ),
    )
}


def help_text() -> str:
    """``--help``: the commands, the exit codes, the config groups with their options and
    the named sweeps; a user's own (``./conf``, ``./sweeps`` or ``$MU2E_CONF_DIR``,
    ``$MU2E_SWEEPS_DIR``) listed beside the package's, after the directory they come from."""
    from mu2e_ablate.config.paths import (
        CONF_DIR,
        SWEEPS_DIR,
        conf_dirs,
        config_groups,
        option_files,
        sweep_files,
    )

    def listing(name: str, files: dict[str, Path], package_dir: Path) -> list[str]:
        """The package's options on the first line, then one line per user directory, a
        user's file named as a package option marked as shadowing it."""
        own = [option for option, path in files.items() if path.parent == package_dir]
        out = [f"  {name:<10} {', '.join(own)}"] if own else []
        for directory in dict.fromkeys(p.parent for p in files.values() if p.parent != package_dir):
            mine = [
                option + (" (shadows the package's)" if (package_dir / path.name).is_file() else "")
                for option, path in files.items()
                if path.parent == directory
            ]
            out.append(f"  {'' if own else name:<10} + {directory}: {', '.join(mine)}")
        return out

    groups = config_groups()
    names = sorted({p.name for d in conf_dirs() for p in d.iterdir() if p.is_dir()})
    lines = [
        "usage: mu2e-ablate [COMMAND] [key=value ...]   (also: python -m mu2e_ablate ...)",
        "",
        "commands:",
        *(f"  {c.name:<10} {c.summary}" for c in COMMANDS.values()),
        "",
        "config groups (choose with group=option; any key can be overridden, e.g. train.timesteps=1e6):",
    ]
    for name in (n for n in names if n in groups):
        lines += listing(name, option_files(name), CONF_DIR / name)
    others = [n for n in names if n not in groups]
    if others:
        lines += ["", "other files of conf/ (read by a command, not chosen with group=option):"]
        for name in others:
            lines += listing(name, option_files(name), CONF_DIR / name)
    lines += [
        "",
        "named sweeps (mu2e-ablate sweep NAME):",
        *listing("sweeps", sweep_files(), SWEEPS_DIR),
        "",
        "your own options and sweeps are searched first (a file named as a package option shadows it):",
        "  ./conf/<group>/NAME.yaml and ./sweeps/NAME.yaml, or the dirs $MU2E_CONF_DIR, $MU2E_SWEEPS_DIR name",
        "every key with its type, default, accepted values and meaning: mu2e-ablate reference",
        "  (yours listed too; the package's alone: docs/configuration.md in the repository)",
        "",
        "examples:",
        *(f"  mu2e-ablate {example:<40} # {what}" for example, what in HELP_EXAMPLES),
        "  (a value holding , [ ] { } ( ) ' \" \\ = is quoted for Hydra: 'results_dir=\"/tmp/a,b\"')",
        "",
        "exit codes: 0 done; 1 runs failed or missing (rerun to retry); 2 bad input or an",
        "expected failure (one line, nothing changed); 130 interrupted.",
    ]
    return "\n".join(lines)


HELP_EXAMPLES = (
    ("experiment=headline seed=3", "one run: train, evaluate, write its record"),
    ("experiment=headline train.timesteps=1e6", "the same with a budget of 1,000,000 env-steps"),
    ("-m experiment=headline,sum seed=0,1", "a multirun: 2 rows x 2 seeds (seeds 0..8 by default)"),
    ("sweep alpha", "the named sweep sweeps/alpha.yaml, then its table and figures"),
    ("table", "the paper's table from the records (tables/ablation.*)"),
    ("tune-pid", "the tuned PID gains alone (results/pid/)"),
    ("reference config.md", "every config key, your own options beside the package's"),
)
"""``--help``'s examples, each a whole command line (tests/test_examples.py runs them)."""


def _expected_errors() -> tuple[type[BaseException], ...]:
    """Failures a user can cause and fix: reported in one line with exit code 2."""
    from mu2e_ablate.config.bounds import ConfigError
    from mu2e_ablate.errors import (
        ExportError,
        GainsError,
        ModelFileError,
        SpillFileError,
        StudyError,
    )
    from mu2e_ablate.experiment.locks import RunLocked
    from mu2e_ablate.experiment.records import RecordError

    return (
        UsageError,
        ConfigError,
        GainsError,
        RecordError,
        RunLocked,
        StudyError,
        ExportError,
        SpillFileError,
        ModelFileError,
    )


def dispatch(args: list[str]) -> int:
    """Run the command named by ``args[0]`` (``run`` when it is an override or a flag),
    on the overrides as ``normalize_overrides`` gives them (``1e6`` for an integer key,
    a non-ASCII path quoted for Hydra)."""
    if args and args[0] in ("-h", "--help", "help"):
        print(help_text())
        return EXIT_OK
    from mu2e_ablate.config.compose import normalize_overrides

    args = normalize_overrides(args)
    if args and args[0] in COMMANDS:
        return COMMANDS[args[0]].handler(args[1:])
    if args and not args[0].startswith("-") and "=" not in args[0]:
        raise UsageError(
            f"unknown command {args[0]!r}: accepted {', '.join(COMMANDS)} or key=value overrides (--help)"
        )
    return COMMANDS["run"].handler(args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mu2e-ablate`` and ``python -m mu2e_ablate``; returns the exit code."""
    from mu2e_ablate.util.process import configure_process

    configure_process()
    args = list(sys.argv[1:] if argv is None else argv)
    from mu2e_ablate.util.redact import forget_secrets, redacted_output, remember_secrets

    expected = _expected_errors()
    started = time.perf_counter()
    # SIGTERM (a scheduler's cancel, kill) stops the work like Ctrl-C does.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    # Every line this command prints, Hydra's and a traceback's included, shows a storage
    # URL's password as *** (util.redact).
    remember_secrets(args)
    try:
        with redacted_output():
            try:
                return _main(args, expected, started)
            except Exception:
                # A bug's traceback, shown as Python would, but through the redacted stream.
                traceback.print_exc()
                return EXIT_RUNS_FAILED
    finally:
        signal.signal(signal.SIGTERM, previous)
        forget_secrets()


def _main(args: list[str], expected: tuple[type[BaseException], ...], started: float) -> int:
    """``main``'s work: the command, its expected failures each as one line and its code."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from mu2e_ablate.config.bounds import shown
    from mu2e_ablate.errors import RunFailed

    try:
        return dispatch(args)
    except expected as err:
        print(f"mu2e-ablate: error: {err}", file=sys.stderr, flush=True)
        return EXIT_BAD_INPUT
    except (HydraException, OmegaConfBaseException) as err:
        # Hydra's grammar or composition refusing the command line, wherever it is read:
        # bad input, in one line (their own messages span several).
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        print(
            f"mu2e-ablate: error: {shown(first, 300)}: accepted key=value overrides as "
            "mu2e-ablate --help lists them",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_BAD_INPUT
    except RunFailed as err:
        print(f"mu2e-ablate: error: {err}", file=sys.stderr, flush=True)
        return EXIT_RUNS_FAILED
    except OSError as err:  # a full disk, a lost mount: say which file and why
        where = f" {shown(str(err.filename), 200)}" if err.filename else ""
        print(
            f"mu2e-ablate: error: cannot write{where}: {err.strerror or err}; free space or fix the "
            "results_dir, then rerun (done records are kept)",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        _stop_workers()
        elapsed = time.perf_counter() - started
        print(
            f"mu2e-ablate: interrupted after {elapsed:.0f} s; done records are kept, rerun to resume",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_INTERRUPTED


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _stop_workers() -> None:
    """End the joblib launcher's worker processes with the sweep (they would go on with the
    queue otherwise); their runs hold no done record, so a rerun trains them again."""
    if "joblib" not in sys.modules:
        return
    from joblib.externals.loky import get_reusable_executor

    get_reusable_executor().shutdown(wait=False, kill_workers=True)


__all__ = ["COMMANDS", "main", "help_text"]

if __name__ == "__main__":
    raise SystemExit(main())
