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
OUTSIDE_FINGERPRINT = ("report",)
"""Package folders left out of the source hash: ``report`` only reads finished records (a
new figure must not retrain a table)."""


@lru_cache(maxsize=1)
def source_files() -> tuple[Path, ...]:
    """The package's Python sources that a run's numbers can depend on, in a fixed order."""
    files = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        parts = path.relative_to(PACKAGE_DIR).parts
        if "__pycache__" in parts or parts[0] in OUTSIDE_FINGERPRINT:
            continue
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
