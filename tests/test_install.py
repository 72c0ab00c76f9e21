"""A non-editable install: the wheel of this checkout installed into a directory of its own,
run from a project directory outside the repository with its own ``conf/`` and ``sweeps/``.

It proves the wheel carries the package's option files and sweeps (package data), and that a
user's row and sweep are found by name beside them, as ``pip install .`` users meet it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from budgets import TINY
from test_user_conf import _project

REPO = Path(__file__).resolve().parents[1]
CACHES = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
COMMANDS = """
import contextlib, io, json, sys
import mu2e_ablate
from mu2e_ablate.cli import main
out = {"where": mu2e_ablate.__file__}
for name, argv in json.loads(sys.argv[1]).items():
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(argv)
    out[name] = {"code": code, "out": stdout.getvalue(), "err": stderr.getvalue()}
with open(sys.argv[2], "w") as f:
    json.dump(out, f)
"""
"""Commands of the installed package in one process, each through ``cli.main`` with its
output captured: {name: argv} (argv[1], JSON) -> {name: {code, out, err}} in argv[2], and
``where``, the file of the package it imported."""


def _run(args: list[str], cwd: Path, site: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MU2E_")}
    env.update(PYTHONPATH=str(site), PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def _seed_numba_cache(installed: Path) -> None:
    """The checkout's compiled numba kernels (``*.nbi``/``*.nbc`` beside its sources, which the
    wheel leaves out) copied beside the installed sources, as a second run of the installed
    package would find its own: numba keys each by the sha256 of its source file, so a kernel
    whose source the wheel changed is compiled again, and one not compiled yet is compiled."""
    for cached in (REPO / "mu2e_ablate").rglob("__pycache__/*.nb[ic]"):
        target = installed / cached.relative_to(REPO / "mu2e_ablate")
        if target.parent.parent.is_dir():
            target.parent.mkdir(exist_ok=True)
            shutil.copy2(cached, target)


@pytest.mark.slow
def test_the_installed_wheel_runs_a_users_row_and_finds_their_sweep(tmp_path, pid_results):
    wheels, site, source = tmp_path / "wheels", tmp_path / "site", tmp_path / "source"
    # built from a copy: setuptools writes its build/ beside the sources
    shutil.copytree(REPO / "mu2e_ablate", source / "mu2e_ablate", ignore=CACHES)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
        + ["-w", str(wheels), str(source)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("mu2e_ablate-*.whl")
    install = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(site),
            str(wheel),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert install.returncode == 0, install.stderr[-2000:]
    _seed_numba_cache(site / "mu2e_ablate")
    project = _project(tmp_path / "project")
    assert (site / "mu2e_ablate" / "conf" / "algo" / "bptt.yaml").is_file()

    results = tmp_path / "results"
    shutil.copytree(pid_results / "pid", results / "pid")  # the tuned gains: the row trains
    # the user's row, on BPTT (the package's conf/algo/bptt.yaml, read from the wheel), by
    # ``python -m mu2e_ablate`` from the project directory
    trained = _run(
        ["-m", "mu2e_ablate", "experiment=my_row", "algo=bptt", "seed=0", f"results_dir={results}"]
        + TINY,
        project,
        site,
    )
    assert trained.returncode == 0, trained.stderr[-2000:]
    (record,) = [json.loads(p.read_text()) for p in results.glob("runs/*/record.json")]
    assert record["status"] == "done" and record["config"]["row"] == "my_row"
    assert record["config"]["reward"]["alpha"] == 0.3

    # The other commands in one more process of the installed package (its ``cli.main``, as
    # the console script calls it): which package it imports, --help, the reference, a table
    commands = {
        "help": ["--help"],
        "reference": ["reference"],
        "table": ["table", "my_study", "seed=1", f"results_dir={results}"],
    }
    report = tmp_path / "commands.json"
    done = _run(["-c", COMMANDS, json.dumps(commands), str(report)], project, site)
    assert done.returncode == 0, done.stderr[-2000:]
    shown = json.loads(report.read_text())
    assert Path(shown["where"]).is_relative_to(site), shown["where"]
    assert shown["help"]["code"] == 0, shown["help"]["err"][-2000:]
    assert f"+ {project}/conf/experiment: my_row" in shown["help"]["out"]
    assert f"+ {project}/sweeps: my_study" in shown["help"]["out"]
    # the reference, read from the wheel's sources, lists the user's row beside the package's
    reference = shown["reference"]
    assert reference["code"] == 0, reference["err"][-2000:]
    assert f"| `my_row` (yours: `{project}/conf/experiment/my_row.yaml`) |" in reference["out"]
    assert "| `headline` |" in reference["out"]
    # the user's sweep by name: planned, and its table refused in one line (no records of it)
    table = shown["table"]
    assert table["code"] == 2
    lines = table["err"].strip().splitlines()
    assert len(lines) == 1 and "no done run records of my_study" in lines[0], lines
