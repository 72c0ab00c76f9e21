"""docs/configuration.md is what ``mu2e_ablate.config.reference`` writes now, it lists every
key of every schema reachable from ``RunConfig`` with what the schema's bounds and checks
accept (the texts its errors show), and it is the same wherever it is made."""

from __future__ import annotations

import dataclasses
import difflib
import typing
from pathlib import Path

import pytest

from mu2e_ablate.config.bounds import ConfigError, field_bounds
from mu2e_ablate.config.compose import compose_run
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


def _fields(cls: type, path: str) -> list[tuple[str, dataclasses.Field]]:
    """Dotted key and field of every field of ``cls`` and of the dataclasses its fields
    hold, found independently of the generator (type hints, and ``GROUP_OPTIONS`` for the
    fields typed ``Any``)."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{path}.{f.name}" if path else f.name
        out.append((key, f))
        hint = hints[f.name]
        inner = [hint, *typing.get_args(hint)]
        if not path and f.name in GROUP_OPTIONS:
            inner = list(GROUP_OPTIONS[f.name][1].values())
        for dc in inner:
            if isinstance(dc, type) and dataclasses.is_dataclass(dc):
                out += [(k, g) for k, g in _fields(dc, key) if k != key]
    return out


def _keys(cls: type, path: str) -> list[str]:
    return list(dict.fromkeys(key for key, _ in _fields(cls, path)))


def test_every_key_of_every_schema_is_listed():
    page = render()
    missing = [key for key in _keys(RunConfig, "") if f"| `{key}` |" not in page]
    assert not missing, missing


def _row(page: str, key: str) -> str:
    return next(line for line in page.splitlines() if line.startswith(f"| `{key}` |"))


def test_ranges_are_read_from_the_bounds_and_the_checks():
    page = render()
    # declared bounds: a field's own; one of a base class; a seed list; two on one field
    assert "a value in [0, 1]" in _row(page, "reward.alpha")
    assert "a non-empty list of widths in [1, 4096]" in _row(page, "policy.critic_hidden")
    assert "[0, 4294967295]" in _row(page, "eval.setting_seeds")
    assert "a non-empty directory path; a path without NUL" in _row(page, "results_dir")
    # a check of RunConfig's across sections lands on the key it names, after the bounds
    assert "one of: reduced, tracking; reduced with algo=bptt" in _row(page, "sim.backend")
    # a check that runs before the bounds is listed before them
    assert "sim.ripple_hz ({len(ripple_hz)}); amplitudes 0 or in [1e-12, 1]" in _row(
        page, "sim.ripple_tune"
    )
    # a sibling option's check never does: PPO's learning rate is "> 0", BPTT's "finite"
    ppo = page.split("### algo=ppo")[1].split("###")[0]
    assert "a finite value" not in _row(ppo, "algo.learning_rate")
    # a preset's value where the schema has none; the YAML's value beside the schema's
    assert "`430`" in _row(page, "sim.n_steps")
    sac = page.split("### algo=sac")[1].split("###")[0]
    assert "`0.9` (schema: `0.99`)" in _row(sac, "algo.gamma")


@pytest.mark.parametrize(
    "override, key",
    [
        ("reward.alpha=2", "reward.alpha"),
        ("sim.monitor_noise=inf", "sim.monitor_noise"),
        ("eval.setting_seeds=[-1]", "eval.setting_seeds"),
        ("results_dir=" + "r" * 300, "results_dir"),
        ("algo=bptt sim.backend=tracking", "sim.backend"),
    ],
)
def test_the_page_says_what_the_error_says(override, key):
    """The accepted text of an error is the one on the page: both come from the same bound
    (or ``_require`` call)."""
    with pytest.raises(ConfigError) as err:
        compose_run(override.split())
    message = str(err.value)
    assert message.startswith(f"{key}=")
    accepted = message.split(" is invalid: accepted ", 1)[1]
    assert accepted in _row(render(), key)


def test_every_declared_bound_is_on_its_row():
    page = render().replace("\\<", "<").replace("\\|", "|")  # the Markdown escapes undone
    for key, f in _fields(RunConfig, ""):
        rows = [line for line in page.splitlines() if line.startswith(f"| `{key}` |")]
        for bound in field_bounds(f):
            assert any(bound.accepted in row for row in rows), (key, bound.accepted)


def test_the_page_ignores_a_users_conf_dir(tmp_path, monkeypatch):
    """The reference describes the package alone: the same page from any directory."""
    before = render()
    (tmp_path / "conf" / "experiment").mkdir(parents=True)
    (tmp_path / "conf" / "experiment" / "mine.yaml").write_text("# @package _global_\nrow: mine\n")
    monkeypatch.chdir(tmp_path)
    assert render() == before and "`mine`" not in before


def test_the_reference_command_lists_a_users_options_beside_the_packages(
    tmp_path, monkeypatch, capsys
):
    from mu2e_ablate.cli import main

    package_page = render()
    (tmp_path / "conf" / "experiment").mkdir(parents=True)
    (tmp_path / "conf" / "sim").mkdir()
    mine = tmp_path / "conf" / "experiment" / "mine.yaml"
    mine.write_text("# My row.\n# @package _global_\nrow: mine\n")
    shadow = tmp_path / "conf" / "sim" / "mu2e.yaml"
    shadow.write_text("# My machine.\nrevolution_us: 1.7\n")
    monkeypatch.chdir(tmp_path)
    assert main(["reference", "page.md"]) == 0
    page = (tmp_path / "page.md").read_text()
    assert f"| `mine` (yours: `{mine}`) | — | row=mine | My row. |" in page
    assert f"- `mu2e` (default) (yours, shadows the package's: `{shadow}`): My machine." in page
    assert "| `headline` |" in page  # the package's options stay
    assert render() == package_page  # the committed page is still the package's alone
    capsys.readouterr()
    assert main(["reference"]) == 0
    assert capsys.readouterr().out == page
    assert main(["reference", "a.md", "b.md"]) == 2
    assert "reference takes at most one argument" in capsys.readouterr().err
    assert not (tmp_path / "a.md").exists()


SYNTHETIC = '''
from dataclasses import dataclass


def _require(ok, key, accepted, value):
    pass


def check_bounds(config, section):
    pass


LIMIT = 8


@dataclass
class Thing:
    """A thing."""

    size: int = 1
    """How big."""
    width: int = 2
    """How wide."""

    def __post_init__(self) -> None:
        _require(self.size >= 1, "thing.size", f"an integer in [1, {LIMIT * 2}]", self.size)
        check_bounds(self, "thing")
        limit = self.size * 2
        _require(self.width < limit, "thing.width", f"a value < {limit}", self.width)
        which = "thing.width"
        _require(self.width > 0, which, "a value > 0", self.width)
'''


def test_the_source_reader_on_a_module_of_its_own(tmp_path, monkeypatch):
    """Docstrings, literal keys, constants evaluated, a local shown as its expression, which
    checks run before ``check_bounds``; a key held in a variable is reported as unread, not
    guessed."""
    import importlib

    from mu2e_ablate.config.schema_source import source_info

    (tmp_path / "synthetic_schema.py").write_text(SYNTHETIC)
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.import_module("synthetic_schema")
    info = source_info("synthetic_schema")
    assert info.field_docs["Thing"] == {"size": "How big.", "width": "How wide."}
    found = [(c.key, c.accepted, c.before_bounds) for c in info.checks["Thing"]]
    assert found == [
        ("thing.size", "an integer in [1, 16]", True),
        ("thing.width", "a value < {size * 2}", False),
    ]
    (unread,) = info.unread["Thing"]
    assert "which" in unread and "line" in unread
