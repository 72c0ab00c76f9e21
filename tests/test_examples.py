"""Every example command line of README.md's code blocks (and of the docs pages that hold
README's former sections: ``DOCUMENTS``) and of ``--help`` runs and exits 0.

The examples are read from the documents themselves, so a documented command that stops
working fails here. Each runs in this process (``mu2e_ablate.cli.main``, as the console
script does) with tiny budgets appended (``BUDGET``: a few seconds per run), in document
order and on one results dir for the module: the tuned PID gains are cached in
``<results_dir>/pid/`` and shared, and ``table``, ``figures`` and ``pid=optuna`` come after
the runs and the study they read. A fan-out (``-m``, a named sweep, a table) gets
``seed=0`` instead of its 9 seeds (``export`` and ``quantize``, which read the table's
records, too). Only the long jobs of ``SKIPPED`` are left out (not skipped: in CI a skipped test fails).
"""

from __future__ import annotations

import glob
import re
import shlex
from pathlib import Path

import pytest
from budgets import SERIAL, TINY

from mu2e_ablate.cli import EXIT_OK, help_text, main

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [
    ROOT / "README.md",
    *(
        ROOT / "docs" / f"{page}.md"
        for page in ("usage", "optuna", "validation", "conventions", "scaling")
    ),
]
"""The pages whose code blocks are examples a user copies."""
PROGRAMS = (("mu2e-ablate",), ("python", "-m", "mu2e_ablate"))

BUDGET = [
    *TINY,
    "tune.n_trials=1",  # optuna: one trial per invocation
    "tune.seeds=[0]",  # optuna target=agent: a trial trains on one seed
    "tune.reports=2",
    "tune.pid_episodes=1",
    "validate.particles=1000",  # validate: the fewest macro-particles it accepts
    "validate.episodes=1",
    "robustness.shifts=[latency_plus1]",  # robustness: one reduced-model shift
    "robustness.n_jobs=1",  # in this process
    "deploy.word_bits=[12]",  # quantize: one word length, one realisation, in this process
    "deploy.realisations=[direct]",
    "deploy.n_jobs=1",
    "deploy.range_spills=2",
    "deploy.hls_check=false",  # export: ONNX checked, no g++ build of hls4ml's C simulation
]
"""Tiny budgets of every command: keys every algorithm and command reads (``TINY``), the
Optuna study's and the tracking validation's (outside a run's identity)."""

SKIPPED = {
    "bench": "the benchmark times fixed workloads that no override shrinks (a default-budget "
    "headline run, B=1024 spills, Optuna workers, a tracked spill): minutes, `make bench`",
}
"""Examples not run, by command, each with the reason: explicitly long jobs only. (``make
table`` and the SLURM and Ray launchers are documented outside code blocks or as make
targets, and are not extracted; tests/test_engines.py runs the launchers.)"""

WITHOUT_OVERRIDES = ("--help", "-h", "help", "reference")
"""Commands that take no ``key=value`` (the budget is not appended)."""
FAN_OUT = ("-m", "--multirun", "sweep", "table", "figures", "robustness", "export", "quantize")
LAUNCHES = ("-m", "--multirun", "sweep")
"""The fan-outs that launch jobs: in this process, one after the other (``budgets.SERIAL``)."""


def _command_lines(text: str) -> list[str]:
    """The ``mu2e-ablate ...`` / ``python -m mu2e_ablate ...`` lines of ``text``, comments
    cut; ``mu2e-ablate a | b | c`` (commands listed on one line) gives one line each."""
    lines: list[str] = []
    for raw in text.splitlines():
        if not raw.strip().startswith(tuple(" ".join(p) + " " for p in PROGRAMS)):
            continue
        words = shlex.split(raw.strip(), comments=True)
        for program in PROGRAMS:
            if tuple(words[: len(program)]) == program:
                rest = words[len(program) :]
                if "|" in rest:  # "mu2e-ablate tune-pid | baseline | optuna"
                    lines += ["mu2e-ablate " + w for w in rest if w != "|"]
                else:
                    lines.append(shlex.join(["mu2e-ablate", *rest]))
    return lines


def readme_examples() -> list[str]:
    """Command lines of the documents' fenced code blocks, in order."""
    text = "\n".join(page.read_text() for page in DOCUMENTS)
    blocks = re.findall(r"^```[a-z]*\n(.*?)^```", text, flags=re.S | re.M)
    return [line for block in blocks for line in _command_lines(block)]


def help_examples() -> list[str]:
    """Command lines of ``--help``: its examples section, and the ``e.g.`` override."""
    text = help_text()
    section = text.split("examples:", 1)[1].split("\n\n", 1)[0] if "examples:" in text else ""
    lines = _command_lines(section)
    lines += ["mu2e-ablate " + e for e in re.findall(r"e\.g\. ([\w./]+=\S+?)\)?:?$", text, re.M)]
    return lines


def examples() -> list[str]:
    """README's then ``--help``'s command lines, each once."""
    return list(dict.fromkeys([*readme_examples(), *help_examples()]))


def _scientific(value: int) -> str:
    """``value`` in scientific notation: 3440 -> 3.44e3."""
    mantissa, exponent = f"{value:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def with_budget(args: list[str], results_dir: Path) -> list[str]:
    """``args`` with ``BUDGET`` and ``results_dir``: a key the example sets gets the tiny
    value, written as the example wrote it (``train.timesteps=1e6`` -> ``=3.44e3``, so the
    notation is still exercised); a fan-out runs seed 0 only, and a launch runs its jobs in
    this process."""
    budget = dict(o.split("=", 1) for o in [*BUDGET, f"results_dir={results_dir}"])
    if any(a in FAN_OUT for a in args[:2]):
        budget["seed"] = "0"
    if any(a in LAUNCHES for a in args[:2]):
        key, value = SERIAL.split("=")
        budget[key] = value
    out = []
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and key in budget:
            tiny = budget.pop(key)
            if "e" in value.lower() and tiny.isdigit():
                tiny = _scientific(int(tiny))
            arg = f"{key}={tiny}"
        out.append(arg)
    return out + [f"{k}={v}" for k, v in budget.items()]


def test_the_documents_hold_examples_of_every_kind():
    """The extraction finds what the documents show (else the test below tests nothing)."""
    found = examples()
    commands = {shlex.split(line)[1] if len(shlex.split(line)) > 1 else "" for line in found}
    assert {"--help", "-m", "sweep", "table", "tune-pid", "optuna"} <= commands, found
    assert any("train.timesteps=1e6" in line for line in help_examples()), help_examples()
    assert set(SKIPPED) <= commands, "an allow-listed example is no longer documented"


@pytest.fixture(scope="module")
def shared_results(tmp_path_factory, pid_results) -> Path:
    """One results dir for all examples: the tuned PID gains (``pid_results``', the session's
    tiny tuning) and the records are shared."""
    import shutil

    results = tmp_path_factory.mktemp("examples") / "results"
    shutil.copytree(pid_results / "pid", results / "pid")
    return results


def _run_here(line: str) -> bool:
    """Every example but the allow-listed long jobs (left out, not skipped: in CI a skip fails)."""
    args = shlex.split(line)[1:]
    return not (args and args[0] in SKIPPED)


@pytest.fixture(scope="module")
def working_dir(tmp_path_factory) -> Path:
    """One working directory for all examples, as a user's shell has: what one example
    writes there (spill files, ``conf/sim/<name>.yaml``) the next one reads."""
    return tmp_path_factory.mktemp("examples_cwd")


def shell_globbed(args: list[str]) -> list[str]:
    """``args`` with each pattern (``*``, ``?``, ``[``) expanded in the working directory as
    a shell would: sorted matches, the pattern itself when nothing matches."""
    out: list[str] = []
    for arg in args:
        matches = sorted(glob.glob(arg)) if "=" not in arg and any(c in arg for c in "*?[") else []
        out += matches or [arg]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("line", [line for line in examples() if _run_here(line)])
def test_documented_example_exits_0(line, shared_results, working_dir, monkeypatch, capfd):
    monkeypatch.chdir(working_dir)  # anything written beside results_dir lands in a temp dir
    args = shell_globbed(shlex.split(line)[1:])
    if args and args[0] in WITHOUT_OVERRIDES:
        full = args
    else:
        full = with_budget(args, shared_results)
    code = main(full)
    out, err = capfd.readouterr()
    assert code == EXIT_OK, f"{shlex.join(full)} -> exit {code}\n{err[-3000:]}"
