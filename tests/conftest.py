"""Shared fixtures: the process settings of every entry point, small configs; the order in
which test files reach ``make test``'s workers; in CI (``MU2E_REQUIRE_ENGINES=1``) a skipped
test fails the run."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import Any

import pytest

from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.util.process import configure_process

configure_process()  # as every entry point of the project does


@pytest.fixture(scope="session")
def sim_cfg():
    return load_sim_config("mu2e")


def _session_dir(tmp_path_factory: pytest.TempPathFactory, name: str) -> tuple[Path, Path, Path]:
    """(the results dir ``name``, its completion mark, its lock file) in the session's temp
    dir, which ``make test``'s workers share (each has a subdirectory of it)."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # the session's
    return shared / name, shared / f"{name}.complete", shared / f"{name}.lock"


@pytest.fixture(scope="session")
def pid_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A results dir whose PID gains are already tuned (tiny budget), tuned once per
    ``make test`` for every worker that asks (the first under a file lock, the others wait and
    read it). Read-only: a test copies its ``pid/`` (``budgets.tiny_run``)."""
    from budgets import TINY

    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.controllers.gains import tuned_gains

    root, complete, lock_path = _session_dir(tmp_path_factory, "pid_results")
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not complete.is_file():
            _, run = compose_run([f"results_dir={root}", *TINY])
            tuned_gains(run, show_progress=False)
            complete.touch()
    return root


@pytest.fixture(scope="session")
def trained_rows(tmp_path_factory: pytest.TempPathFactory, pid_results: Path) -> Path:
    """A results dir with the done records of ``TRAINED_ROWS``, trained once per ``make test``
    for every worker that asks (the first builds it under a file lock, the others wait and
    read it), on ``pid_results``' PID gains. Read-only: a test that writes beside the records
    copies it first."""
    import shutil

    from budgets import SERIAL, TINY, TRAINED_ROWS, cli

    results, complete, lock_path = _session_dir(tmp_path_factory, "trained_rows")
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not complete.is_file():
            shutil.copytree(pid_results / "pid", results / "pid", dirs_exist_ok=True)
            proc = cli(*TRAINED_ROWS, f"results_dir={results}", *TINY, SERIAL)
            assert proc.returncode == 0, proc.stderr[-3000:]
            complete.touch()
    return results


# ------------------------------------------------ the order of the files (pytest-xdist)

LONG_FILES = (
    "test_sweep.py",
    "test_robustness.py",
    "test_tune.py",
    "test_engines.py",
    "test_trust.py",
    "test_examples.py",
    "test_faults.py",
)
"""The files that train sweeps or start engines (a minute or more each). ``make test`` hands
whole files to its workers (``--dist loadfile``) in collection order: these go first, so the
short files fill the gaps and the workers finish together. Only the order changes."""


def pytest_configure(config: pytest.Config) -> None:
    """``make test``'s files in the order below: pytest-xdist (3.7 on) hands out the files of
    ``--dist loadfile`` by their number of tests, most first, unless told not to, so the long
    files of few tests (the sweeps, the engines) started last and one worker ran them alone."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False  # as --no-loadscope-reorder


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept


# ---------------------------------------------------------------- CI: no skipped test

REQUIRE_ENGINES = "MU2E_REQUIRE_ENGINES"
"""Set to 1 in CI (``.ci/run``): every engine is installed there, so a skipped test is a
test that did not run, and the run fails, naming each skipped test and why."""

_skipped: list[tuple[str, str]] = []


def _required() -> bool:
    return os.environ.get(REQUIRE_ENGINES) == "1"


def _skip_reason(report: pytest.CollectReport | pytest.TestReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:  # (path, line, "Skipped: why")
        return str(longrepr[2]).removeprefix("Skipped: ")
    return str(longrepr)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.skipped and not hasattr(report, "wasxfail"):  # an xfail is not a skip
        _skipped.append((report.nodeid, _skip_reason(report)))


def pytest_collectreport(report: pytest.CollectReport) -> None:
    if report.skipped:  # a module skipped as a whole (pytest.skip(allow_module_level=True))
        _skipped.append((report.nodeid, _skip_reason(report)))


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if _required() and _skipped and exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.hookimpl(trylast=True)  # after the durations, beside the short summary
def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    if not (_required() and _skipped):
        return
    terminalreporter.section(f"{REQUIRE_ENGINES}=1: skipped tests fail the run", sep="=", red=True)
    for nodeid, reason in _skipped:
        terminalreporter.line(f"SKIPPED {nodeid}: {reason}", red=True)
