"""Named sweeps: the files of ``sweeps/`` read into multirun arguments, and the table that
the ``table``, ``figures`` and ``robustness`` commands ask for (a named sweep, or ``-m``
overrides) with the plan of its runs.

A sweep file (``sweeps/<name>.yaml``, the user's sweeps dir searched before the package's)
names its rows' experiments and overrides, its seeds, its reference row and how many of its
first rows are the paper's; see ``SWEEP_KEYS``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import yaml

from mu2e_ablate.config.bounds import ConfigError, shown
from mu2e_ablate.config.paths import conf_dirs, sweep_files, sweeps_dirs
from mu2e_ablate.experiment.planning import DEFAULT_SEEDS, SweepPlan, plan_sweep, with_default_seeds
from mu2e_ablate.experiment.requests import PAPER_TABLE, TableRequest, table_request

SWEEP_KEYS = ("description", "experiments", "overrides", "seeds", "reference", "paper_rows")
"""Keys of a sweep file: ``experiments`` (list), ``overrides`` (list of sweep overrides),
``seeds`` (list), ``reference`` (the label of the row the others are tested against),
``paper_rows`` (how many of the first rows are the paper's table)."""


def named_sweep(name: str) -> dict:
    """Read and check ``sweeps/<name>.yaml`` (or a path to a .yaml file); see ``SWEEP_KEYS``.
    A name is looked up in the user's sweeps dir first (``./sweeps`` or ``$MU2E_SWEEPS_DIR``),
    then in the package's (``config.paths.sweep_files``)."""
    conf_dirs()  # a bad MU2E_CONF_DIR: its one line before the sweep's runs are composed
    found = sweep_files()
    path = Path(name) if name.endswith(".yaml") else found.get(name)
    if path is None or not path.is_file():
        dirs = ", ".join(str(d) for d in sweeps_dirs())
        raise ConfigError(
            f"sweep {name!r} is unknown: accepted {list(found)} (the .yaml files of {dirs}) "
            "or a path to a .yaml file"
        )
    return check_sweep_spec(path, _read_yaml(path))


def _read_yaml(path: Path) -> object:
    """The YAML of the sweep file ``path``; one line if it is no UTF-8 text or no YAML."""
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(
            f"sweep file {path} is no UTF-8 text: accepted a YAML mapping of {', '.join(SWEEP_KEYS)}"
        ) from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ConfigError(
            f"sweep file {path} is no valid YAML{where}: accepted a YAML mapping of "
            f"{', '.join(SWEEP_KEYS)}"
        ) from None


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


_SWEEP_TYPES: dict[str, tuple[str, Callable[[object], bool]]] = {
    "description": ("a string", lambda v: isinstance(v, str)),
    "experiments": (
        "a list of experiment names",
        lambda v: isinstance(v, list) and all(isinstance(e, str) for e in v),
    ),
    "overrides": (
        "a list of key=value overrides",
        lambda v: isinstance(v, list) and all(isinstance(o, str | int | float) for o in v),
    ),
    "seeds": (
        "a non-empty list of integer seeds",
        lambda v: isinstance(v, list) and len(v) > 0 and all(_is_int(s) for s in v),
    ),
    "reference": ("a row label (a string)", lambda v: isinstance(v, str)),
    "paper_rows": (
        "an integer >= 0",
        lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
    ),
}
"""What each key of a sweep file accepts: the text of the message, and its test."""


def check_sweep_spec(path: Path, spec: object) -> dict:
    """``spec``, read from the sweep file ``path``, as a mapping of ``SWEEP_KEYS`` each of
    the type it needs (``_SWEEP_TYPES``); else one line naming the file and the key."""
    if spec is None:
        return {}
    if not isinstance(spec, dict):
        raise ConfigError(
            f"sweep file {path} holds a {type(spec).__name__}, not a mapping: accepted a YAML "
            f"mapping of {', '.join(SWEEP_KEYS)}"
        )
    unknown = set(spec) - set(SWEEP_KEYS)
    if unknown:
        raise ConfigError(
            f"sweep file {path} has unknown keys {sorted(map(str, unknown))}: accepted "
            f"{', '.join(SWEEP_KEYS)}"
        )
    for key, (accepted, test) in _SWEEP_TYPES.items():
        if key in spec and not test(spec[key]):
            raise ConfigError(
                f"sweep file {path}: {key}: {shown(repr(spec[key]))} is invalid: accepted {accepted}"
            )
    return spec


def sweep_args(spec: dict, extra: Sequence[str]) -> list[str]:
    """Multirun arguments of a named sweep; ``extra`` overrides (``seed=0,1`` among them) win."""
    args = [f"experiment={','.join(spec['experiments'])}"] if spec.get("experiments") else []
    args += [str(o) for o in spec.get("overrides", [])]
    extra = list(extra)
    if not any(a.startswith("seed=") for a in extra):
        args.append("seed=" + ",".join(str(s) for s in spec.get("seeds", DEFAULT_SEEDS)))
    return args + extra


def sweep_request_args(name: str, extra: Sequence[str]) -> tuple[list[str], str | None, int]:
    """A named sweep's multirun arguments, reference row and paper-row count."""
    spec = named_sweep(name)
    return sweep_args(spec, extra), spec.get("reference"), int(spec.get("paper_rows", 0))


def requested_table(args: Sequence[str]) -> tuple[TableRequest, str]:
    """The table that ``table``/``figures`` arguments ask for, and its results dir:
    ``[NAME] [overrides]`` (a named sweep, ``paper_table`` when no name is given) or
    ``-m overrides`` (the rows of that multirun)."""
    request, plan = requested_plan(args)
    return request, plan.runs[0].results_dir


def requested_plan(args: Sequence[str]) -> tuple[TableRequest, SweepPlan]:
    """The table ``args`` ask for (as ``requested_table``) and the plan of its runs."""
    args = list(args)
    if any(a in ("-m", "--multirun") for a in args):
        sweep = with_default_seeds([a for a in args if a not in ("-m", "--multirun")])
        name, reference, paper_rows = "multirun", None, 0
    else:
        name = (
            args.pop(0)
            if args and "=" not in args[0] and not args[0].startswith("-")
            else PAPER_TABLE
        )
        sweep, reference, paper_rows = sweep_request_args(name, args)
        name = Path(name).stem
    plan = plan_sweep(with_default_seeds(sweep))
    return sweep_table_request(plan, name, reference, paper_rows), plan


def sweep_table_request(
    plan: SweepPlan, name: str, reference: str | None = None, paper_rows: int = 0
) -> TableRequest:
    """``requests.table_request`` of a planned sweep, but the one row of a named sweep that
    names no experiment (``_one_unnamed_row``: a blank sweep file) is labelled by the
    sweep's name, not by every override of the command line (``results_dir`` among them).

    Raises:
        ConfigError: ``reference`` names no row (the message lists the labels).
    """
    if name == "multirun" or not _one_unnamed_row(plan):
        return table_request(plan.overrides, plan.runs, name, reference, paper_rows)
    request = table_request(plan.overrides, plan.runs, name, None, paper_rows)
    if reference is not None and reference != name:
        raise ConfigError(
            f"reference row {reference!r} is not a row of sweep {name}: accepted one of {[name]}"
        )
    return replace(request, rows=(replace(request.rows[0], label=name),), reference=reference)


def _one_unnamed_row(plan: SweepPlan) -> bool:
    """The plan's runs make one row and name no experiment: a blank sweep file (empty or
    comments only), or one of constant overrides. ``requests.table_request`` would label
    that row with every override of the command line, ``results_dir`` and the training
    budget among them; the sweep's name is the label a user expects."""
    rows = {
        tuple(o for o in over if o.partition("=")[0].lstrip("+~") != "seed")
        for over in plan.overrides
    }
    named = any(o.lstrip("+~").startswith("experiment=") for over in plan.overrides for o in over)
    return len(rows) == 1 and not named
