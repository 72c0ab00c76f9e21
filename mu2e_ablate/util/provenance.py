"""Provenance of a result: software versions, git commit, stable config hashes."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import subprocess
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import Any

PACKAGE_DIR = Path(__file__).resolve().parent.parent
"""The package's directory: the sources the code fingerprint reads, the checkout git asks."""


@lru_cache(maxsize=1)
def git_commit() -> str:
    """Commit of the checkout (suffix ``-dirty`` with uncommitted changes), or ``unknown``."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=PACKAGE_DIR,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=PACKAGE_DIR,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def versions() -> dict[str, str]:
    """Versions of Python and of the libraries that shape a result."""
    import gymnasium
    import numpy
    import stable_baselines3
    import torch

    import mu2e_ablate

    return {
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "numpy": numpy.__version__,
        "gymnasium": gymnasium.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "mu2e_ablate": mu2e_ablate.__version__,
        "git_commit": git_commit(),
        "code_fingerprint": code_fingerprint(),
    }


FINGERPRINT_LIBRARIES = ("torch", "numpy", "scipy", "numba", "stable_baselines3", "gymnasium")
"""The libraries whose version is part of the code fingerprint: the ones whose numerics a
run's numbers go through."""
NUMERIC_CODE = (
    # the physics: the spill models, their disturbance, the robustness shifts, tracking
    "sim",
    # the task: features, rewards, metrics, the closed loop and its compiled kernels
    "task",
    # the gymnasium env the RL agents train in
    "envs",
    # the baselines: the PID, PID+R and their tuning
    "controllers",
    # the agents: policies, RL and BPTT training
    "agents",
    # the fixed-point emulation of an exported controller (absent from an older checkout)
    "deploy",
    # the config's derived quantities (a property such as the spill's step count) and the
    # presets read outside Hydra (the env's, a ceiling's algo=bptt, the PID+R state)
    "config/schema.py",
    "config/algo_schema.py",
    "config/study_schema.py",
    "config/presets.py",
    # a run: training, the held-out evaluation, the record's figures; which BPTT run is a
    # record's ceiling (its sdf_ceiling, vs_ceiling, headroom)
    "experiment/run.py",
    "experiment/ceilings.py",
    # the studies' own numbers, cached under the code that made them: robustness scores,
    # the fixed-point builds (quantize, export), Optuna's trials and gains, the validation
    "studies/robustness.py",
    "studies/deployment.py",
    "studies/quantize.py",
    "studies/export.py",
    "studies/optuna.py",
    "studies/validate.py",
    # one torch thread per process: the order of a reduction's sums, hence its rounding
    "util/process.py",
)
"""The package's code that can move a number of a record, a gains file or a study's cache,
by path inside the package: a folder stands for every ``.py`` under it. Listed, not
derived: everything else (``OUTSIDE_FINGERPRINT``) can change what is shown, checked or
written, never a number, so an edit of it leaves every record current. A listed folder
that does not exist hashes nothing."""

OUTSIDE_FINGERPRINT = (
    # what is shown: --help, the configuration reference and its reading of the schema's
    # source, errors, the package's version string
    "cli.py",
    "__main__.py",
    "__init__.py",
    "errors.py",
    "config/reference.py",
    "config/schema_source.py",
    # what is checked, found and composed (a config's values are in its run id)
    "config/__init__.py",
    "config/bounds.py",
    "config/compose.py",
    "config/paths.py",
    # the record's identity and files, the sweep's plan, launch, locks and progress, the
    # table's request and its reading of records
    "experiment",
    # tables and figures, from finished records only (a new figure must not retrain a table)
    "report",
    # the benchmark's timings, and the studies' package
    "studies/__init__.py",
    "studies/bench.py",
    "studies/bench_backend.py",
    # the calibration: its numbers land in a preset's YAML, and a preset's values are in the
    # run id of every run that uses it (spill files in and out, the fit, its command)
    "calibration",
    "studies/calibrate.py",
    "studies/spills.py",
    # files, progress, provenance, the redaction of secrets
    "util",
)
"""The rest of the package, by path inside it (a folder: every ``.py`` under it not in
``NUMERIC_CODE``): outside the code fingerprint. Every source file is in one of the two
lists (``tests/test_fingerprint_scope.py``), so a new module is placed by a decision."""


def _listed(relative: Path, entries: tuple[str, ...]) -> bool:
    """Whether the path inside the package is one of ``entries`` or under one of them."""
    return any(relative == Path(e) or Path(e) in relative.parents for e in entries)


@lru_cache(maxsize=1)
def source_files() -> tuple[Path, ...]:
    """The package's Python sources that can move a number (``NUMERIC_CODE``), in a fixed
    order."""
    files = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        relative = path.relative_to(PACKAGE_DIR)
        if "__pycache__" not in relative.parts and _listed(relative, NUMERIC_CODE):
            files.append(path)
    return tuple(files)


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """12-hex-digit fingerprint of the code behind a run's numbers: the bytes of every file
    of ``source_files()`` (by path inside the package) and the versions of
    ``FINGERPRINT_LIBRARIES``. Unlike the git commit it sees uncommitted edits and an
    installed copy without a checkout, and it ignores commits that touch nothing here.

    The config is not part of it: the run's id already covers the config.
    """
    import importlib

    digest = hashlib.sha256()
    for path in source_files():
        digest.update(path.relative_to(PACKAGE_DIR).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    libraries = {
        name: str(importlib.import_module(name).__version__) for name in FINGERPRINT_LIBRARIES
    }
    return stable_hash({"source": digest.hexdigest(), "libraries": libraries}, 12)


def stable_hash(payload: Any, length: int = 12) -> str:
    """Hex digest of a JSON-serialisable payload, independent of dict order."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


@lru_cache(maxsize=1)
def installed_distributions() -> dict[str, str]:
    """Every installed distribution with its version (the environment behind a result)."""
    from importlib.metadata import distributions

    return dict(sorted((d.metadata["Name"] or "?", d.version) for d in distributions()))


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(started: str) -> dict[str, Any]:
    """Where and when a result was made: host, CPU, start and finish times [UTC], and the
    hash of the installed distributions (their list is in ``environment``)."""
    dists = installed_distributions()
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "started": started,
        "finished": utc_now(),
        "environment_hash": stable_hash(dists, 12),
        "environment": dists,
    }
