"""The code fingerprint covers exactly the code that can move a number (``NUMERIC_CODE``):
an edit there makes every record stale, an edit anywhere else (the docs generator, --help,
the report) leaves them current."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from mu2e_ablate.util import provenance
from mu2e_ablate.util.provenance import NUMERIC_CODE, OUTSIDE_FINGERPRINT, PACKAGE_DIR

MOVES_A_NUMBER = [
    "task/kernels.py",
    "task/adjoint.py",
    "task/features.py",
    "sim/reduced.py",
    "controllers/gains.py",
    "agents/bptt.py",
    "envs/spill_env.py",
    "experiment/run.py",
    "experiment/ceilings.py",
    "config/schema.py",
    "util/process.py",
    "studies/robustness.py",
    "deploy/emulate.py",
]
"""A file of each kind of numeric code."""

MOVES_NO_NUMBER = [
    "config/reference.py",
    "config/schema_source.py",
    "cli.py",  # --help's text
    "config/compose.py",
    "experiment/records.py",
    "experiment/sweep.py",
    "report/figures.py",
    "studies/bench.py",
    "util/redact.py",
]
"""Files of code that shows, checks or writes, never computes a number."""


@pytest.fixture
def package_copy(tmp_path, monkeypatch) -> Iterator[Path]:
    """A copy of the package's sources that ``code_fingerprint`` reads instead."""
    copy = tmp_path / "mu2e_ablate"
    shutil.copytree(PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(provenance, "PACKAGE_DIR", copy)
    yield copy
    monkeypatch.undo()
    fingerprint()  # the caches of the real package again


def fingerprint() -> str:
    provenance.source_files.cache_clear()
    provenance.code_fingerprint.cache_clear()
    return provenance.code_fingerprint()


def edited(path: Path) -> str:
    """The fingerprint with ``path`` edited (a line added to it), then the edit undone."""
    text = path.read_text()
    path.write_text(text + "\nEDITED = 1\n")
    try:
        return fingerprint()
    finally:
        path.write_text(text)


def test_an_edit_of_numeric_code_changes_the_fingerprint(package_copy):
    base = fingerprint()
    for name in MOVES_A_NUMBER:
        assert edited(package_copy / name) != base, f"an edit of {name} left the fingerprint"
        assert fingerprint() == base
    new = package_copy / "deploy" / "new_format.py"  # a new module of a numeric folder
    new.write_text("SCALE = 2\n")
    assert fingerprint() != base


def test_an_edit_of_the_docs_generator_or_help_leaves_the_fingerprint(package_copy):
    base = fingerprint()
    for name in MOVES_NO_NUMBER:
        assert edited(package_copy / name) == base, f"an edit of {name} moved the fingerprint"


def test_the_fingerprint_without_deploy(package_copy):
    """A checkout without ``deploy/`` (it is listed by name) has a fingerprint all the same,
    not the one with it."""
    base = fingerprint()
    shutil.rmtree(package_copy / "deploy")
    without = fingerprint()
    assert len(without) == 12 and without != base
    assert not any("deploy" in p.parts for p in provenance.source_files())


def test_every_source_file_is_placed_inside_or_outside_the_fingerprint():
    """Each ``.py`` of the package is numeric code or listed outside, so a new module is
    placed by a decision; each entry of the lists names a real file or folder."""
    relative = [
        p.relative_to(PACKAGE_DIR)
        for p in sorted(PACKAGE_DIR.rglob("*.py"))
        if "__pycache__" not in p.parts
    ]
    numeric = [r for r in relative if provenance._listed(r, NUMERIC_CODE)]
    unplaced = [
        str(r)
        for r in relative
        if r not in numeric and not provenance._listed(r, OUTSIDE_FINGERPRINT)
    ]
    assert unplaced == [], f"place these in NUMERIC_CODE or OUTSIDE_FINGERPRINT: {unplaced}"
    assert [PACKAGE_DIR / r for r in numeric] == list(provenance.source_files())
    for entry in (*NUMERIC_CODE, *OUTSIDE_FINGERPRINT):
        assert (PACKAGE_DIR / entry).exists(), entry
    for name in MOVES_NO_NUMBER:
        assert Path(name) not in numeric, name
