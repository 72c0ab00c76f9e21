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


def _run(args: list[str], cwd: Path, site: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MU2E_")}
    env.update(PYTHONPATH=str(site), PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.slow
def test_the_installed_wheel_runs_a_users_row_and_finds_their_sweep(tmp_path):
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
    project = _project(tmp_path / "project")
    where = _run(["-c", "import mu2e_ablate; print(mu2e_ablate.__file__)"], project, site)
    assert Path(where.stdout.strip()).is_relative_to(site), where.stdout + where.stderr
    assert (site / "mu2e_ablate" / "conf" / "algo" / "bptt.yaml").is_file()

    shown = _run(["-m", "mu2e_ablate", "--help"], project, site)
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert f"+ {project}/conf/experiment: my_row" in shown.stdout
    assert f"+ {project}/sweeps: my_study" in shown.stdout
    # the reference, read from the wheel's sources, lists the user's row beside the package's
    reference = _run(["-m", "mu2e_ablate", "reference"], project, site)
    assert reference.returncode == 0, reference.stderr[-2000:]
    assert f"| `my_row` (yours: `{project}/conf/experiment/my_row.yaml`) |" in reference.stdout
    assert "| `headline` |" in reference.stdout

    results = tmp_path / "results"
    # the user's row, on BPTT (the package's conf/algo/bptt.yaml, read from the wheel)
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
    # the user's sweep by name: planned, and its table refused in one line (no records of it)
    table = _run(
        ["-m", "mu2e_ablate", "table", "my_study", "seed=1", f"results_dir={results}"],
        project,
        site,
    )
    assert table.returncode == 2
    lines = table.stderr.strip().splitlines()
    assert len(lines) == 1 and "no done run records of my_study" in lines[0], lines
