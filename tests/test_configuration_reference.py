"""docs/configuration.md is what ``mu2e_ablate.config.reference`` writes now, it lists every
key of every schema reachable from ``RunConfig``, and it is the same wherever it is made."""

from __future__ import annotations

import dataclasses
import difflib
import typing
from pathlib import Path

from mu2e_ablate.config.reference import DOC_PATH, REGENERATE, render
from mu2e_ablate.config.schema import GROUP_OPTIONS, RunConfig

ROOT = Path(__file__).resolve().parents[1]


def test_the_committed_reference_is_what_the_generator_writes():
    page = ROOT / DOC_PATH
    committed = page.read_text() if page.is_file() else ""
    fresh = render()
    diff = list(
        difflib.unified_diff(
            committed.splitlines(), fresh.splitlines(), "committed", "generated", lineterm="", n=0
        )
    )
    assert committed == fresh, (
        f"{DOC_PATH} is out of date with the schema or conf/: regenerate it with `{REGENERATE}` "
        f"(python -m mu2e_ablate.config.reference {DOC_PATH}) and commit it; first differences:\n"
        + "\n".join(diff[:40])
    )


def _keys(cls: type, path: str) -> list[str]:
    """Dotted keys of ``cls`` and of the dataclasses its fields hold, found independently
    of the generator (type hints, and ``GROUP_OPTIONS`` for the fields typed ``Any``)."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{path}.{f.name}" if path else f.name
        out.append(key)
        hint = hints[f.name]
        inner = [hint, *typing.get_args(hint)]
        if not path and f.name in GROUP_OPTIONS:
            inner = list(GROUP_OPTIONS[f.name][1].values())
        for dc in inner:
            if isinstance(dc, type) and dataclasses.is_dataclass(dc):
                out += [k for k in _keys(dc, key) if k != key]
    return out


def test_every_key_of_every_schema_is_listed():
    page = render()
    missing = [key for key in _keys(RunConfig, "") if f"| `{key}` |" not in page]
    assert not missing, missing


def _row(page: str, key: str) -> str:
    return next(line for line in page.splitlines() if line.startswith(f"| `{key}` |"))


def test_ranges_are_read_from_the_checks():
    page = render()
    # a literal key; a key of an f-string over a loop of names; a helper's check
    assert "a value in [0, 1]" in _row(page, "reward.alpha")
    assert "a finite value >= 0" in _row(page, "sim.monitor_noise")
    assert "[0, 4294967295]" in _row(page, "eval.setting_seeds")
    assert "at most 255 bytes" in _row(page, "results_dir")
    # a check of RunConfig's across sections lands on the key it names
    assert "with algo=bptt" in _row(page, "sim.backend")
    # a sibling option's check never does: PPO's learning rate is "> 0", BPTT's "finite"
    ppo = page.split("### algo=ppo")[1].split("###")[0]
    assert "a finite value" not in _row(ppo, "algo.learning_rate")
    # a preset's value where the schema has none; the YAML's value beside the schema's
    assert "`430`" in _row(page, "sim.n_steps")
    sac = page.split("### algo=sac")[1].split("###")[0]
    assert "`0.9` (schema: `0.99`)" in _row(sac, "algo.gamma")


def test_the_page_ignores_a_users_conf_dir(tmp_path, monkeypatch):
    """The reference describes the package alone: the same page from any directory."""
    before = render()
    (tmp_path / "conf" / "experiment").mkdir(parents=True)
    (tmp_path / "conf" / "experiment" / "mine.yaml").write_text("# @package _global_\nrow: mine\n")
    monkeypatch.chdir(tmp_path)
    assert render() == before and "`mine`" not in before


SYNTHETIC = '''
from dataclasses import dataclass


def _require(ok, key, accepted, value):
    pass


LIMIT = 8


def _require_small(key, value):
    _require(value < LIMIT, key, f"a value < {LIMIT}", value)


@dataclass
class Thing:
    """A thing."""

    size: int = 1
    """How big."""
    width: int = 2
    """How wide."""

    def __post_init__(self) -> None:
        _require(self.size >= 1, "thing.size", f"an integer in [1, {LIMIT * 2}]", self.size)
        for key in ("size", "width"):
            _require_small(f"thing.{key}", getattr(self, key))
        which = "thing.width"
        _require(self.width > 0, which, "a value > 0", self.width)
'''


def test_the_source_reader_on_a_module_of_its_own(tmp_path, monkeypatch):
    """Docstrings, literal keys, keys of a loop, a helper's text, constants evaluated; a
    key held in a variable is reported as unread, not guessed."""
    import importlib

    from mu2e_ablate.config.reference import source_info

    (tmp_path / "synthetic_schema.py").write_text(SYNTHETIC)
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.import_module("synthetic_schema")
    info = source_info("synthetic_schema")
    assert info.field_docs["Thing"] == {"size": "How big.", "width": "How wide."}
    found = {(c.key, c.accepted) for c in info.checks["Thing"]}
    assert found == {
        ("thing.size", "an integer in [1, 16]"),
        ("thing.size", "a value < 8"),
        ("thing.width", "a value < 8"),
    }
    (unread,) = info.unread["Thing"]
    assert "which" in unread and "line" in unread
