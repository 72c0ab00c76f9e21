"""Compose and validate a run's config from command-line overrides, with one-line errors.

Hydra's own messages for a bad override span several lines and mention its search path;
users need the key and what would be accepted. ``compose_run`` composes with Hydra's
compose API (the same config tree as ``python -m mu2e_ablate``: the user's conf dir, then
the package's, see ``config.paths``), then checks types and ranges, and turns every failure
into a ``ConfigError`` with one line.
``normalize_overrides`` runs first, on the raw command line: it refuses an overlong value,
quotes a value Hydra's grammar cannot read unquoted (a non-ASCII path) and writes an
integer key's ``1e6`` as ``1000000``, so every command sees overrides Hydra accepts.
Every composition of this package goes through ``hydra_compose``, which registers the
schemas and the user's conf dir first (``register``): which command composes first does
not matter.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import os
import re
import tempfile
import typing
from collections.abc import Sequence
from decimal import Decimal, InvalidOperation
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import MissingConfigException, OverrideParseException
from omegaconf import DictConfig, OmegaConf

from mu2e_ablate.config.bounds import ConfigError, check_path, shown
from mu2e_ablate.config.paths import CONF_DIR, conf_dirs, option_files, register_user_conf
from mu2e_ablate.config.schema import GROUP_OPTIONS, RunConfig, register_configs, to_run_config


def register() -> None:
    """Register with Hydra what a composition of ``conf/config.yaml`` needs: the schemas
    (``register_configs``; a second call stores the same entries again) and the user's conf
    dir (``register_user_conf``). Idempotent and cheap, so called before every composition
    (``hydra_compose``) and before the Hydra app starts (``experiment.app.launch``), not once
    at some import: a plan composed before any run (``table -m ... hydra.launcher.n_jobs=1``)
    needs the schemas as much as a run does, and a launcher's job run in this process resets
    Hydra's plugins."""
    register_configs()
    register_user_conf()


def hydra_compose(overrides: Sequence[str], *, return_hydra_config: bool = False) -> DictConfig:
    """``conf/config.yaml`` composed with ``overrides`` by Hydra's compose API, registered
    first (``register``), Hydra's global state cleared before and after: the one place this
    package composes. Hydra's exceptions pass through (``compose_run`` explains them)."""
    register()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose(
                "config", overrides=list(overrides), return_hydra_config=return_hydra_config
            )
    finally:
        GlobalHydra.instance().clear()


def _schema_at(path: str, cfg: DictConfig | None) -> type | None:
    """The dataclass behind the config node at dotted ``path`` ("" = top level): taken from
    the composed ``cfg`` where given (option groups hold their option's schema), else from
    the type hints of ``RunConfig``."""
    if cfg is not None:
        node = OmegaConf.select(cfg, path) if path else cfg
        if isinstance(node, DictConfig):
            schema = OmegaConf.get_type(node)
            if isinstance(schema, type) and dataclasses.is_dataclass(schema):
                return schema
    node_type: type = RunConfig
    for part in [p for p in path.split(".") if p]:
        hints = typing.get_type_hints(node_type) if dataclasses.is_dataclass(node_type) else {}
        if part not in hints or not isinstance(hints[part], type):
            return None
        node_type = hints[part]
    return node_type if dataclasses.is_dataclass(node_type) else None


def _field_types(path: str, cfg: DictConfig | None = None) -> dict[str, str]:
    """Field name -> type name of the schema node at dotted ``path``."""
    schema = _schema_at(path, cfg)
    if schema is None:
        return {}
    return {
        name: getattr(hint, "__name__", str(hint))
        for name, hint in typing.get_type_hints(schema).items()
    }


def _compose_without(overrides: Sequence[str], key: str) -> DictConfig | None:
    """The config composed from the group choices alone (``algo=sac``, ``experiment=...``),
    so the node above ``key`` has the schema of the chosen option."""
    rest = [
        o for o in overrides if "." not in o.split("=")[0] and o.split("=")[0].lstrip("+~") != key
    ]
    try:
        return hydra_compose(rest)
    except Exception:
        return None


MOVED_KEYS = {"algo.iterations": "train.bptt_steps", "algo.spills": "train.bptt_spills"}
"""Keys that were renamed: an override of the old name is refused with the new one named."""


def _is_dir(path: Path) -> bool:
    """``path.is_dir()``, False for a name the OS refuses (too long)."""
    try:
        return path.is_dir()
    except OSError:
        return False


def _group_options(group: str) -> list[str]:
    """The options of config group ``group`` (its YAML files in the user's conf dir and the
    package's), sorted; none when it is not one."""
    if not any(_is_dir(d / group) for d in conf_dirs()):
        return []
    return list(option_files(group))


def explain(err: Exception, overrides: Sequence[str]) -> ConfigError:
    """A one-line ``ConfigError`` for any failure to compose ``overrides`` (Hydra's grammar,
    an unknown key or option, a wrong type, a range check)."""
    if isinstance(err, ConfigError):
        return err
    if isinstance(err, OverrideParseException):
        return unparsable(err.override, err)
    if isinstance(err, OSError) and not isinstance(err, MissingConfigException):
        # Hydra looks a group and its option up as files: a name no file can have (too
        # long) fails in the OS, not as a missing group or option.
        filename = str(err.filename or "")
        for override in overrides:
            key, _, value = override.partition("=")
            group = key.lstrip("+~")
            if group and group in filename and not any(_is_dir(d / group) for d in conf_dirs()):
                parent = group.rpartition(".")[0]
                keys = ", ".join(sorted(_field_types(parent) or _field_types("")))
                where = (
                    f"under '{parent}'" if parent and _field_types(parent) else "at the top level"
                )
                return ConfigError(
                    f"unknown config key '{shown(group)}': accepted keys {where}: {keys}"
                )
            if value and value in filename:
                listed = ",".join(_group_options(group))
                return ConfigError(
                    f"{group}={shown(value)} is unknown: accepted {group}={{{listed}}}"
                )
        reason = err.strerror or type(err).__name__
        return ConfigError(
            f"cannot compose the config ({reason}): accepted key=value overrides (mu2e-ablate --help)"
        )
    if isinstance(err, MissingConfigException):
        options = sorted(o for o in (err.options or []) if not o.endswith("_schema"))
        group = (err.missing_cfg_file or "").rpartition("/")[0] or (err.missing_cfg_file or "")
        given = next((o for o in overrides if o.split("=")[0].lstrip("+~") == group), group)
        return ConfigError(f"{shown(given)} is unknown: accepted {group}={{{','.join(options)}}}")
    message = str(err).splitlines()[0] if str(err) else type(err).__name__
    if message.startswith("Could not override '"):
        key = message.split("'")[1]
        parent = key.rpartition(".")[0]
        accepted: list[str] = sorted(_field_types(parent, _compose_without(overrides, key)))
        while parent and not accepted:  # 'foo.bar' with no node 'foo': name the nearest real node
            parent = parent.rpartition(".")[0]
            accepted = sorted(_field_types(parent))
        where = f"under '{parent}'" if parent else "at the top level"
        moved = f" (it is now {MOVED_KEYS[key]})" if key in MOVED_KEYS else ""
        return ConfigError(
            f"unknown config key '{key}'{moved}: accepted keys {where}: {', '.join(accepted)}"
        )
    cause = err.__cause__
    if message.startswith("Error merging override "):
        override = message.removeprefix("Error merging override ")
        key = override.split("=")[0].lstrip("+~")
        parent, _, leaf = key.rpartition(".")
        expected = _field_types(parent, _compose_without(overrides, key)).get(leaf)
        wanted = f"a value of type {expected}" if expected else "a value of the schema's type"
        if expected == "int":
            wanted = "an integer (1000000, 1e6 or 2.5e3; not 1.5 or 1e-3)"
        return ConfigError(f"{shown(override)} is invalid: accepted {wanted}")
    detail = f": {str(cause).splitlines()[0]}" if cause is not None and str(cause) else ""
    return ConfigError(
        f"cannot compose the config ({shown(message, 200)}{shown(detail, 200)}): accepted "
        "key=value overrides of the keys and options that mu2e-ablate --help lists"
    )


MAX_OVERRIDE_CHARS = 4096
"""Longest ``key=value`` accepted: PATH_MAX, the longest path Linux takes, is longer than
any value of this config needs (a path, a list of frequencies); a longer one is a mistake."""

_SPECIAL = frozenset(",[]{}()'\"\\=")
"""Characters of Hydra's override grammar (sweeps, lists, dicts, quotes, escapes): a value
holding one is never quoted behind the user's back."""

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_NUMBERS = re.compile(rf"\s*{_NUMBER}(?:\s*,\s*{_NUMBER})*\s*")


@functools.cache
def _parser() -> OverridesParser:
    return OverridesParser.create()


def _parse_error(override: str) -> Exception | None:
    """Why Hydra's grammar refuses ``override``, or None when it parses."""
    try:
        _parser().parse_override(override)
    except Exception as err:
        return err
    return None


def unparsable(override: str, err: Exception) -> ConfigError:
    """The one line for an override Hydra's grammar refuses, showing the quoting that works."""
    key, _, value = override.partition("=")
    why = str(err).splitlines()[0] if str(err) else type(err).__name__
    quote = "'" if '"' in value else '"'
    example = f"{key}={quote}{value}{quote}"
    return ConfigError(
        f"{shown(override)} cannot be parsed ({shown(why, 120)}): accepted Hydra's override "
        f"grammar: a key of letters, digits and _ . / + ~ and a value quoted when it holds "
        f"characters such as , [ ] {{ }} ( ) ' \" \\ = (in the shell: '{shown(example)}')"
    )


def _is_int_key(key: str) -> bool:
    """Whether some schema types the config key at dotted ``key`` as ``int`` (for a group
    with one schema per option, any option's: ``1e3`` -> ``1000`` is harmless for a float)."""
    head, _, rest = key.partition(".")
    roots: list[type] = list(GROUP_OPTIONS[head][1].values()) if head in GROUP_OPTIONS else []
    path = rest if roots else key
    if not roots:
        roots = [RunConfig]
    for node_type in roots:
        parts = path.split(".")
        for part in parts[:-1]:
            hint = typing.get_type_hints(node_type).get(part)
            if not (isinstance(hint, type) and dataclasses.is_dataclass(hint)):
                break
            node_type = hint
        else:
            if dataclasses.is_dataclass(node_type) and (
                typing.get_type_hints(node_type).get(parts[-1]) is int
            ):
                return True
    return False


def _as_integer(literal: str) -> str:
    """A number literal of an exact integer (``1e6``, ``2.5e3``, ``3.0``) as its digits;
    any other literal (``1.5``, ``1e-3``, digits already) unchanged, for the schema to judge."""
    text = literal.strip()
    if not any(c in text for c in ".eE"):
        return literal
    try:
        value = Decimal(text)
    except InvalidOperation:
        return literal
    # An exponent beyond 100 digits is out of every range; leave it to the type check.
    if not value.is_finite() or value != value.to_integral_value() or value.adjusted() > 100:
        return literal
    return str(int(value))


def normalize_overrides(args: Sequence[str]) -> list[str]:
    """The command line's ``key=value`` items as Hydra should get them; other items (the
    command, flags, a sweep name) unchanged. Idempotent.

    - A value longer than ``MAX_OVERRIDE_CHARS`` is refused.
    - A value Hydra's grammar refuses unquoted only for its characters (non-ASCII, ``~``,
      ``#``, ``;``, ``&``) and holding none of the grammar's own (``_SPECIAL``, ``${``) is
      single-quoted: ``results_dir=/tmp/é`` works as typed. Quoting such a value changes
      nothing else: unquoted it could only have been a string.
    - An integer key's exact integers in scientific or decimal notation become digits, in a
      plain value or a comma list (``train.timesteps=1e6`` -> ``1000000``, ``=1e5,2e5``).

    Raises:
        ConfigError: an overlong override, or one the grammar refuses even quoted (one line
            showing the quoting that works).
    """
    out: list[str] = []
    for arg in args:
        key, sep, value = arg.partition("=")
        if not sep or arg.startswith("-"):
            out.append(arg)
            continue
        if len(arg) > MAX_OVERRIDE_CHARS:
            raise ConfigError(
                f"{shown(key)}={shown(value)} is too long: accepted an override of at most "
                f"{MAX_OVERRIDE_CHARS} characters"
            )
        err = _parse_error(arg)
        if err is not None:
            quoted = f"{key}='{value}'"
            if any(c in _SPECIAL for c in value) or "${" in value or _parse_error(quoted):
                raise unparsable(arg, err)
            arg = quoted
        elif _NUMBERS.fullmatch(value) and _is_int_key(key.lstrip("+~")):
            arg = f"{key}=" + ",".join(_as_integer(v) for v in value.split(","))
        out.append(arg)
    return out


def check_output_dir(key: str, path: str) -> None:
    """``path`` (the value of ``key``) must be a directory this process can write, or
    creatable as one: probed by making and removing a directory in its nearest existing
    ancestor, so a bad one costs one line before any work, not a traceback after it.

    Raises:
        ConfigError: naming ``key``, the path and what is wrong with it.
    """
    check_path(key, path)
    probe = Path(path)
    try:
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if not probe.is_dir():
            raise ConfigError(
                f"{key}={shown(path)} is invalid: {shown(str(probe))} is a file; accepted a directory path"
            )
    except OSError as err:
        reason = err.strerror or os.strerror(err.errno or errno.EIO)
        raise ConfigError(
            f"{key}={shown(path)} is invalid: {shown(str(probe))}: {reason}; accepted a "
            "writable directory"
        ) from None
    check_writable(key, path, probe)


def check_writable(key: str, path: str, directory: Path) -> None:
    """``directory`` (``path`` itself, an ancestor, or a folder below it that a command
    writes into) takes a new directory: made and removed, since a mode bit says nothing of
    a read-only mount, and root passes every mode check.

    Raises:
        ConfigError: naming ``key``, the directory and why.
    """
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".mu2e-probe-", dir=directory))
    except OSError as err:
        reason = err.strerror or os.strerror(err.errno or errno.EIO)
        raise ConfigError(
            f"{key}={shown(path)} is invalid: cannot create directories in "
            f"{shown(str(directory), 200)} ({reason}); accepted a writable directory"
        ) from None


def check_hydra_dirs(overrides: Sequence[str], multirun: bool) -> None:
    """Hydra creates ``hydra.run.dir`` (one run) or ``hydra.sweep.dir`` (a multirun) when it
    starts the job, after the checks; an override of either is probed here, beforehand
    (``check_output_dir``). An interpolation is resolved against the run's overrides; one
    that cannot be resolved yet (``${hydra.job.num}``) is probed up to its first ``${``."""
    conf_dirs()  # a bad MU2E_CONF_DIR: its one line before anything else
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    given = [o for o in overrides if o.split("=")[0].lstrip("+~") == key]
    if not given:
        return
    value = given[-1].partition("=")[2]
    path = value
    if "${" in value:
        plain = [o for o in overrides if "=" in o and not o.startswith("-") and "," not in o]
        try:
            path = str(OmegaConf.select(hydra_compose(plain, return_hydra_config=True), key))
        except Exception:
            path = value.split("${")[0] or "."
    check_output_dir(key, path.strip().strip("'\""))


def compose_run(overrides: Sequence[str] = ()) -> tuple[DictConfig, RunConfig]:
    """Compose ``conf/config.yaml`` with ``overrides``; returns (DictConfig, typed RunConfig).

    The user's conf dir (``config.paths.user_conf_dir``) is searched before the package's.
    """
    conf_dirs()  # a bad MU2E_CONF_DIR: its one line, not Hydra's
    overrides = normalize_overrides(overrides)
    try:
        cfg = hydra_compose(overrides)
        return cfg, to_run_config(cfg)
    except Exception as err:  # whatever composing the command line raises: one line
        raise explain(err, overrides) from None
