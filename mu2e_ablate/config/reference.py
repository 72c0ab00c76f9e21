"""The configuration reference, ``docs/configuration.md``, generated from the schema and the
package's config tree; ``make docs`` (``python -m mu2e_ablate.config.reference [PATH]``)
writes it, and ``tests/test_configuration_reference.py`` fails when the committed page
differs from what this module writes now.

Everything is found, none of it listed here: the keys are the fields of ``RunConfig`` and
of every dataclass reachable from it (through its type hints, and through
``GROUP_OPTIONS`` for the groups with one schema per option, whose fields are typed
``Any``); the groups are the entries of ``conf/config.yaml``'s defaults list, their
options the YAML files of ``conf/<group>/``; any other directory of ``conf/`` (read by a
command, not chosen with ``group=option``) is listed under its own heading without keys.
Each key shows its type (the annotation as written), its default (the schema's, or the
value of the group's default option where the YAML sets it), what it accepts and its
docstring. What a key accepts is the text of the bounds declared on its field
(``bounds.field_bounds``, read from the running dataclasses: the same objects that check
the values) and of the checks that relate several fields, the ``_require(ok, key,
accepted, value)`` calls in the schema's methods, listed in the order they run. Attribute
docstrings and those calls exist only in the source, so ``config.schema_source`` reads
them with ``ast``; a call's ``key`` must be a string literal, and the page ends with the
checks whose key could not be read.

The committed page describes the package alone, so it is the same on every machine.
``mu2e-ablate reference`` renders it with a user's conf dir (``./conf``,
``$MU2E_CONF_DIR``) searched first, as Hydra searches it: their options listed beside the
package's, each marked with the file it comes from.
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mu2e_ablate.config.bounds import field_bounds
from mu2e_ablate.config.paths import (
    CONF_DIR,
    CONF_ENV,
    PRIMARY_CONFIG,
    SWEEPS_ENV,
    conf_dirs,
    config_groups,
    option_file,
    option_files,
)
from mu2e_ablate.config.presets import option_values, read_yaml_mapping
from mu2e_ablate.config.schema import GROUP_OPTIONS, RunConfig
from mu2e_ablate.config.schema_source import Check, source_info

TITLE = "# Configuration reference"
"""The page's first line: a file that starts with it may be replaced by a new page."""


DOC_PATH = Path("docs/configuration.md")
"""Where ``make docs`` writes the page, relative to the repository's root."""
REGENERATE = "make docs"
"""The command that regenerates the page (it runs ``python -m mu2e_ablate.config.reference``)."""

# ------------------------------------------------------------------ the schema's tree


def _dataclasses_in(hint: Any) -> list[type]:
    """The dataclasses a type hint holds (``X``, ``list[X]``, ``X | None``, ``dict[str, X]``)."""
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return [hint]
    return [dc for arg in typing.get_args(hint) for dc in _dataclasses_in(arg)]


def _type_name(f: dataclasses.Field) -> str:
    """A field's type as its annotation is written."""
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


_NO_DEFAULT = object()


def _schema_default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    if f.default is dataclasses.MISSING or f.default == "???":  # omegaconf.MISSING
        return _NO_DEFAULT
    return f.default


def _value(value: Any) -> str:
    """A value as it is written in YAML and on the command line."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, str):
        return value if value else '""'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_value(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _markdown(text: str) -> str:
    """Docstring text as Markdown: RST literals (````x````) as code spans, and a ``<`` outside
    them escaped (``<results_dir>`` would read as an HTML tag)."""
    parts = text.replace("``", "`").split("`")
    return "`".join(p if i % 2 else p.replace("<", "\\<") for i, p in enumerate(parts))


def _cell(text: str) -> str:
    """Text for one cell of a Markdown table (or one list item): one line, ``|`` escaped
    (GitHub's tables need it even in a code span)."""
    return " ".join(_markdown(text).replace("|", "\\|").split())


def _code(value: Any) -> str:
    return "`" + _value(value).replace("|", "\\|") + "`"


# ------------------------------------------------------------------ the YAML files


@dataclass(frozen=True)
class Tree:
    """Where the page reads the YAML files: the package's ``conf/`` alone (the committed
    page), or with ``user`` the user's conf dir first, as Hydra searches it."""

    user: bool = False

    def options(self, directory: str) -> list[str]:
        """The options of ``conf/<directory>/``."""
        if self.user:
            return sorted(option_files(directory))
        return sorted(p.stem for p in (CONF_DIR / directory).glob("*.yaml"))

    def path(self, directory: str, option: str) -> Path:
        """The file of ``directory/option`` that a run reads."""
        found = option_file(directory, option) if self.user else None
        return found if found is not None else CONF_DIR / directory / f"{option}.yaml"

    def mark(self, directory: str, option: str) -> str:
        """`` (yours: PATH)`` for a user's file (``, shadows the package's`` when the package
        has one of that name); empty for the package's."""
        path = self.path(directory, option)
        if path.parent == CONF_DIR / directory:
            return ""
        shadows = ", shadows the package's" if (CONF_DIR / directory / path.name).is_file() else ""
        return f" (yours{shadows}: `{path}`)"

    def values(self, group: str, option: str) -> dict[str, Any]:
        """The keys ``group/option`` sets, its group's base options merged in
        (``presets.option_values`` on this tree's files)."""
        return option_values(group, option, self.path)

    def directories(self) -> list[str]:
        """The directories of ``conf/`` (the user's too, with ``user``)."""
        roots = conf_dirs() if self.user else [CONF_DIR]
        return sorted({p.name for root in roots for p in root.iterdir() if p.is_dir()})


PACKAGE_TREE = Tree()


def describe(path: Path) -> str:
    """What a YAML file is: its ``description`` key, else its leading comment."""
    node = read_yaml_mapping(path)
    if isinstance(node.get("description"), str):
        return node["description"]
    lines = []
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        if not line.startswith("# @package"):
            lines.append(line.lstrip("#").strip())
    return " ".join(lines)


def _flat(node: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key, value in node.items():
        if isinstance(value, dict) and value:
            out += _flat(value, f"{prefix}{key}.")
        else:
            out.append(f"{prefix}{key}={_value(value)}")
    return out


# ------------------------------------------------------------------ the page


@dataclass
class _Page:
    tree: Tree = PACKAGE_TREE
    lines: list[str] = field(default_factory=list)
    used: set[Check] = field(default_factory=set)
    all_checks: list[Check] = field(default_factory=list)

    def add(self, *lines: str) -> None:
        self.lines.extend(lines)


def _checks_of(
    page: _Page, cls: type, f: dataclasses.Field[Any], key: str, parents: list[type]
) -> list[str]:
    """The ``accepted`` texts for the field ``f`` of ``cls`` at dotted ``key``, in the order
    they are checked: ``cls``'s ``_require`` checks naming it that run before the declared
    bounds, the bounds, the rest of ``cls``'s (its bases' included), then those of the
    classes that hold it (``RunConfig``'s checks across sections); never a sibling
    option's (``algo=sac``'s for ``algo=ppo``)."""
    own = _checks_named(cls.__mro__, key)
    held = _checks_named(parents, key)
    page.used.update(own + held)
    texts = [c.accepted for c in own if c.before_bounds]
    texts += [bound.accepted for bound in field_bounds(f)]
    texts += [c.accepted for c in own if not c.before_bounds] + [c.accepted for c in held]
    return list(dict.fromkeys(texts))


def _checks_named(classes: Sequence[type], key: str) -> list[Check]:
    return [
        check
        for owner in classes
        if dataclasses.is_dataclass(owner)
        for check in source_info(owner.__module__).checks.get(owner.__name__, [])
        if check.key == key
    ]


def _docs_of(cls: type) -> dict[str, str]:
    """Field -> attribute docstring of ``cls``, its bases' included."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__):
        if dataclasses.is_dataclass(base):
            docs.update(source_info(base.__module__).field_docs.get(base.__name__, {}))
    return docs


def _field_table(
    page: _Page,
    cls: type,
    path: str,
    preset: dict[str, Any],
    preset_label: str,
    parents: list[type],
) -> list[tuple[str, type]]:
    """The table of ``cls``'s fields at ``path``; returns the fields that hold dataclasses."""
    docs = _docs_of(cls)
    hints = typing.get_type_hints(cls)
    nested: list[tuple[str, type]] = []
    page.add(
        f"| key | type | default{preset_label} | accepted | description |", "|---|---|---|---|---|"
    )
    for f in dataclasses.fields(cls):
        key = f"{path}.{f.name}" if path else f.name
        schema_default = _schema_default(f)
        if f.name in preset:
            default = _code(preset[f.name])
            if schema_default is not _NO_DEFAULT and schema_default != preset[f.name]:
                default += f" (schema: {_code(schema_default)})"
        elif schema_default is not _NO_DEFAULT:
            default = _code(schema_default)
        else:
            default = "none (required)"
        accepted = "; ".join(_checks_of(page, cls, f, key, parents)) or "any " + _type_name(f)
        inner = _dataclasses_in(hints.get(f.name))
        nested += [(f.name, dc) for dc in inner]
        doc = docs.get(f.name, "")
        if inner:
            doc += " " + ", ".join(f"`{dc.__name__}`: see `{key}` below" for dc in inner)
        page.add(
            f"| `{key}` | `{_cell(_type_name(f))}` | {default} | {_cell(accepted)} | {_cell(doc)} |"
        )
    return nested


def _class_doc(cls: type) -> str:
    return _markdown(inspect.cleandoc(cls.__doc__ or ""))


def _section(
    page: _Page, cls: type, path: str, preset: dict[str, Any], label: str, parents: list[type]
) -> None:
    page.add(_class_doc(cls), "")
    nested = _field_table(page, cls, path, preset, label, parents)
    page.add("")
    for name, dc in nested:
        page.add(f"### `{path}.{name}`: `{dc.__name__}`", "")
        _section(page, dc, f"{path}.{name}", {}, "", [*parents, cls])


def _options_list(page: _Page, group: str, default: str | None, schemas: bool) -> None:
    page.add(f"Options (`{group}=NAME`, the files of `conf/{group}/`):", "")
    for option in page.tree.options(group):
        mark = (" (default)" if option == default else "") + page.tree.mark(group, option)
        sets = "" if schemas else _sets(page.tree, group, option, default)
        page.add(f"- `{option}`{mark}: {_cell(describe(page.tree.path(group, option)))}{sets}")
    page.add("")


def _sets(tree: Tree, group: str, option: str, default: str | None) -> str:
    """What an option changes relative to the default option, for a group of one schema."""
    if default is None or option == default:
        return ""
    base, mine = tree.values(group, default), tree.values(group, option)
    changed = [k for k, v in mine.items() if base.get(k) != v]
    return f" (sets {', '.join(f'`{k}`' for k in changed)})" if changed else ""


def _top_level(page: _Page, groups: dict[str, str | None], primary: dict[str, Any]) -> None:
    page.add(
        "## Top-level keys",
        "",
        _class_doc(RunConfig),
        "",
        "| key | type | default | accepted | description |",
        "|---|---|---|---|---|",
    )
    docs = _docs_of(RunConfig)
    hints = typing.get_type_hints(RunConfig)
    for f in dataclasses.fields(RunConfig):
        inner = _dataclasses_in(hints.get(f.name))
        if f.name in groups or f.name in GROUP_OPTIONS or inner:
            default = _code(groups[f.name]) if groups.get(f.name) else "—"
            kind = "group" if f.name in groups else "section"
            options = (
                f"options: {', '.join(page.tree.options(f.name))}" if f.name in groups else "—"
            )
            what = ", ".join(f"`{dc.__name__}`" for dc in inner) or "one schema per option"
            page.add(
                f"| `{f.name}` | {kind} | {default} | {options} | {what}: see [{f.name}](#{f.name}) |"
            )
            continue
        schema_default = _schema_default(f)
        value = primary.get(f.name, schema_default)
        default = _code(value) if value is not _NO_DEFAULT else "none (required)"
        accepted = "; ".join(_checks_of(page, RunConfig, f, f.name, [])) or "any " + _type_name(f)
        page.add(
            f"| `{f.name}` | `{_cell(_type_name(f))}` | {default} | {_cell(accepted)} | "
            f"{_cell(docs.get(f.name, ''))} |"
        )
    for group in (g for g in groups if g not in {f.name for f in dataclasses.fields(RunConfig)}):
        page.add(
            f"| `{group}` | group | {_code(groups[group]) if groups[group] else 'none'} | "
            f"options: {', '.join(page.tree.options(group))} | keys of other groups set together: see [{group}](#{group}) |"
        )
    page.add(
        "",
        "Keys under `hydra.` are Hydra's own: the launcher of a multirun and its settings "
        "(`hydra/launcher=submitit_slurm`, `hydra.launcher.n_jobs=4`), see "
        "[scaling.md](scaling.md).",
        "",
    )


def _global_group(page: _Page, group: str) -> None:
    """A group without a schema of its own (``experiment``: ``# @package _global_``): each
    option's group choices and keys."""
    page.add(
        f"## {group}",
        "",
        f"A group without keys of its own: each file of `conf/{group}/` sets keys of the other "
        "groups and chooses their options (`# @package _global_`). Keys given on the command "
        "line override it.",
        "",
        "| option | chooses | sets | description |",
        "|---|---|---|---|",
    )
    for option in page.tree.options(group):
        path = page.tree.path(group, option)
        node = read_yaml_mapping(path)
        chooses = []
        for entry in node.get("defaults", []):
            if isinstance(entry, dict):
                for key, value in entry.items():
                    chooses.append(f"{str(key).removeprefix('override ').lstrip('/')}={value}")
        sets = _flat({k: v for k, v in node.items() if k != "defaults"})
        page.add(
            f"| `{option}`{page.tree.mark(group, option)} | {_cell(' '.join(chooses)) or '—'} | "
            f"{_cell(' '.join(sets)) or '—'} | {_cell(describe(path))} |"
        )
    page.add("")


def _other_directories(page: _Page, others: list[str], docs: dict[str, str]) -> None:
    page.add(
        "## Other files of conf/",
        "",
        "Directories of `conf/` that are no config group: neither a field of `RunConfig` nor "
        "an entry of `conf/config.yaml`'s defaults list, so no `group=NAME` chooses their "
        "files; a command reads them by name.",
        "",
    )
    for name in others:
        readers = [f"`{key}`" for key, doc in docs.items() if f"conf/{name}/" in doc]
        by = f" Named by {', '.join(readers)}." if readers else ""
        page.add(f"### conf/{name}/", "", f"Files of `conf/{name}/`.{by}", "")
        page.add("| file | keys | description |", "|---|---|---|")
        for option in page.tree.options(name):
            path = page.tree.path(name, option)
            keys = ", ".join(f"`{k}`" for k in read_yaml_mapping(path) if k != "description") or "—"
            mark = page.tree.mark(name, option)
            page.add(f"| `{option}`{mark} | {keys} | {_cell(describe(path))} |")
        page.add("")


def _all_docs(cls: type, path: str, seen: set[type]) -> dict[str, str]:
    """Dotted key -> docstring of every field below ``cls`` (to find who names a directory)."""
    out: dict[str, str] = {}
    if cls in seen:
        return out
    seen.add(cls)
    docs = _docs_of(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{path}.{f.name}" if path else f.name
        out[key] = docs.get(f.name, "")
        for dc in _dataclasses_in(hints.get(f.name)):
            out.update(_all_docs(dc, key, seen))
    return out


INTRO = f"""\
{TITLE}

Every key of a run's config, its type, default, accepted values and meaning. Generated from
`mu2e_ablate/config/schema.py`, `algo_schema.py` and `study_schema.py` (types, defaults, range
checks, docstrings) and the YAML files of `mu2e_ablate/conf/`; do not edit by hand. Regenerate with `{REGENERATE}`
(`python -m mu2e_ablate.config.reference docs/configuration.md`);
`tests/test_configuration_reference.py` fails when this page is out of date.

Any key is set on the command line as `key=value` (`train.timesteps=1e6`, `reward.alpha=0.3`),
a group's option as `group=NAME` (`algo=sac`, `experiment=headline`); a key the chosen
schema does not have, a wrong type or a value out of range is refused in one line.
*accepted* is the text of the schema's range checks (a `{{key}}` in it is that key's value);
*any T* means the schema checks only the type.

## Your own options and sweeps

A project keeps its own rows, presets and sweeps outside the package:
`conf/<group>/NAME.yaml` and `sweeps/NAME.yaml` in the working directory, or in the
directories that `{CONF_ENV}` and `{SWEEPS_ENV}` name, are searched before the package's
(`mu2e_ablate/conf/`, `mu2e_ablate/sweeps/`). So `conf/experiment/my_row.yaml` runs as
`mu2e-ablate experiment=my_row` and `sweeps/my_study.yaml` as `mu2e-ablate sweep my_study`;
`mu2e-ablate --help` lists them beside the package's, after the directory they come from,
and `mu2e-ablate reference [PATH]` writes this page with them in it, each marked with its file.

- **User first**: a user's file named as a package option (`conf/sim/mu2e.yaml`) shadows
  it, for every command and wherever the option is read (Hydra's composition and the
  presets read without Hydra: a ceiling's `algo=bptt`, the PID+R baseline's
  `state=pid_act_res`), and `--help` marks it `(shadows the package's)`. A shadowed
  option changes the resolved config and so the run ids of the runs that choose it.
- The primary config is always the package's: a `config.yaml` at the top of the user's
  conf dir (another Hydra project's, most likely) is refused in one line.
- `{CONF_ENV}` or `{SWEEPS_ENV}` naming no directory is refused in one line; unset
  (or empty), `./conf` and `./sweeps` are used when they exist.
- The user's conf dir joins Hydra's search path before the package's through a
  `SearchPathPlugin` (`mu2e_ablate/config/paths.py`); `hydra.searchpath` would append it
  after the package's, so it could add options but never shadow one.
"""


def render(tree: Tree = PACKAGE_TREE) -> str:
    """The whole page, as ``make docs`` writes it (with ``Tree(user=True)``: as
    ``mu2e-ablate reference`` prints it, the user's options beside the package's)."""
    page = _Page(tree)
    groups = config_groups()
    primary = read_yaml_mapping(CONF_DIR / f"{PRIMARY_CONFIG}.yaml")
    page.all_checks = [
        check
        for cls in _reachable()
        for check in source_info(cls.__module__).checks.get(cls.__name__, [])
    ]
    page.add(INTRO)
    fields = [f.name for f in dataclasses.fields(RunConfig)]
    hints = typing.get_type_hints(RunConfig)
    sections = [n for n in fields if n in GROUP_OPTIONS or n in groups or _dataclasses_in(hints[n])]
    contents = ["Top-level keys", *sections]
    others = [n for n in tree.directories() if n not in groups and n not in fields]
    contents += [g for g in groups if g not in fields]
    page.add("Contents: " + " · ".join(f"[{c}](#{_anchor(c)})" for c in contents), "")
    _top_level(page, groups, primary)
    for name in sections:
        default = groups.get(name)
        if name in GROUP_OPTIONS:
            _option_schemas(page, name, default)
            continue
        cls = _dataclasses_in(hints[name])[0]
        if name in groups:
            page.add(f"## {name}", "", f"`{cls.__name__}`, a config group.", "")
            _options_list(page, name, default, schemas=False)
            preset = tree.values(name, default) if default else {}
            _section(
                page, cls, name, preset, f" (`{name}={default}`)" if default else "", [RunConfig]
            )
        else:
            own = primary.get(name) if isinstance(primary.get(name), dict) else {}
            page.add(f"## {name}", "", f"`{cls.__name__}`, set by `{name}.KEY=value`.", "")
            _section(page, cls, name, own or {}, "", [RunConfig])
    for group in (g for g in groups if g not in fields):
        _global_group(page, group)
    if others:
        _other_directories(page, others, _all_docs(RunConfig, "", set()))
    _notes(page)
    return "\n".join(page.lines).rstrip() + "\n"


def _option_schemas(page: _Page, group: str, default: str | None) -> None:
    """A group with one schema per option: each option's own table."""
    key, schemas = GROUP_OPTIONS[group]
    page.add(
        f"## {group}",
        "",
        f"One schema per option, named by `{group}.{key}`: a key the chosen option does not "
        f"read is refused. Default `{group}={default}`.",
        "",
    )
    _options_list(page, group, default, schemas=True)
    for option in page.tree.options(group):
        schema = schemas.get(option)
        if schema is None:
            page.add(f"### {group}={option}", "", "No schema of its own in `GROUP_OPTIONS`.", "")
            continue
        page.add(f"### {group}={option}: `{schema.__name__}`", "")
        values = page.tree.values(group, option)
        _section(page, schema, group, values, f" (`{group}={option}`)", [RunConfig])


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, spaces as dashes, punctuation dropped."""
    kept = "".join(c for c in heading.lower() if c.isalnum() or c in " -_")
    return kept.replace(" ", "-")


def _reachable() -> list[type]:
    """Every dataclass reachable from ``RunConfig``: through type hints, and through
    ``GROUP_OPTIONS`` for the groups typed ``Any``; bases included (their checks)."""
    found: list[type] = []
    todo: list[type] = [
        RunConfig,
        *(s for _, opts in GROUP_OPTIONS.values() for s in opts.values()),
    ]
    while todo:
        cls = todo.pop()
        if cls in found:
            continue
        found.append(cls)
        todo += [b for b in cls.__mro__[1:] if dataclasses.is_dataclass(b)]
        for hint in typing.get_type_hints(cls).values():
            todo += _dataclasses_in(hint)
    return found


def _notes(page: _Page) -> None:
    unread = [
        u for cls in _reachable() for u in source_info(cls.__module__).unread.get(cls.__name__, [])
    ]
    unused = [c for c in page.all_checks if c not in page.used]
    page.add("## Checks not shown", "")
    if not unread and not unused:
        page.add("Every range check of the schema is shown above.")
        return
    page.add(
        "Range checks whose key the generator could not read (no string literal), or whose key "
        "is no field; see the source:",
        "",
    )
    page.add(*(f"- {_cell(u)}" for u in unread))
    page.add(*(f"- {c.where}: `{c.key}`: {_cell(c.accepted)}" for c in unused))


def write(path: Path = DOC_PATH, tree: Tree = PACKAGE_TREE) -> Path:
    """Write the page to ``path`` (atomically: a reader never sees half a page); returns it."""
    from mu2e_ablate.util.atomic import write_text_atomic

    write_text_atomic(path, render(tree))
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m mu2e_ablate.config.reference [PATH]`` (default ``docs/configuration.md``)."""
    args = sys.argv[1:] if argv is None else argv
    print(f"wrote {write(Path(args[0]) if args else DOC_PATH)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
