"""The options of the config tree read without Hydra: the ``conf/sim`` and ``conf/state``
presets (the gymnasium env and the tests build configs from them; composing inside a
running Hydra job would reset Hydra's global state), any option of a group with one schema
per option (``load_option("algo", "bptt")``), and, for every group, the keys an option's
file sets with its defaults list merged in (``option_values``, which the configuration
reference reads too). A file is looked up as Hydra looks it up: the user's conf dir first,
then the package's (``config.paths.option_file``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from omegaconf import OmegaConf

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.paths import option_file, option_files
from mu2e_ablate.config.schema import GROUP_OPTIONS, SimConfig, StateConfig, build_schema


def available_presets() -> list[str]:
    """Names of the ``conf/sim/*.yaml`` presets (the user's and the package's)."""
    return list(option_files("sim"))


OptionFinder = Callable[[str, str], Path | None]
"""(group, option) -> its YAML file, None when there is none."""


def read_yaml_mapping(path: Path) -> dict[str, Any]:
    """The mapping of keys a YAML file of the config tree holds (empty for an empty file).

    Raises:
        ConfigError: the file is no YAML, or holds something other than a mapping.
    """
    try:
        node = OmegaConf.to_container(OmegaConf.load(path))
    except yaml.YAMLError as err:
        where = getattr(err, "problem_mark", None)
        line = f" (line {where.line + 1})" if where is not None else ""
        raise ConfigError(f"{path} is no valid YAML{line}: fix or remove it") from None
    if node is None:
        return {}
    if not isinstance(node, dict):
        raise ConfigError(f"{path} holds a {type(node).__name__}: accepted a mapping of keys")
    return {str(k): v for k, v in node.items()}


def option_values(
    group: str,
    option: str,
    find: OptionFinder = option_file,
    unknown: str | None = None,
    _chain: tuple[Path, ...] = (),
) -> dict[str, Any]:
    """The keys ``conf/<group>/<option>.yaml`` sets, with the options of the same group that
    its defaults list names merged in as Hydra merges them (in list order, ``_self_`` last
    unless placed); the option's schema entry (``ppo_schema``) and the other groups' choices
    (``override /policy: pid``) add no keys here. ``find`` looks a file up (by default the
    user's conf dir first, as Hydra does).

    Raises:
        ConfigError: ``group=option`` has no file (``unknown``, when given, is the message),
            a file is no YAML mapping, or a defaults entry names no option of the group or
            comes back to a file of its own chain.
    """
    path = find(group, option)
    if path is None or not path.is_file():
        raise ConfigError(unknown or f"{group}={option} has no file conf/{group}/{option}.yaml")
    if path in _chain:
        loop = " -> ".join(p.stem for p in (*_chain, path))
        raise ConfigError(
            f"{path}: its defaults list loops ({loop}): accepted a list without a loop"
        )
    node = read_yaml_mapping(path)
    own = {k: v for k, v in node.items() if k != "defaults"}
    entries = node.get("defaults") or []
    if not isinstance(entries, list):
        raise ConfigError(f"{path}: defaults={entries!r} is invalid: accepted a list")
    schemas = {f"{name}_schema" for name in GROUP_OPTIONS.get(group, ("", {}))[1]}
    merged: dict[str, Any] = {}
    for entry in entries:
        if entry == "_self_":
            merged.update(own)
        elif isinstance(entry, str) and entry not in schemas:
            no_option = (
                f"{path}: defaults entry {entry!r} names no option of conf/{group}/: "
                "accepted an option of the group, _self_, or another group's choice"
            )
            merged.update(option_values(group, Path(entry).name, find, no_option, (*_chain, path)))
    if "_self_" not in entries:
        merged.update(own)
    return merged


def load_sim_config(preset: str = "mu2e", **overrides: Any) -> SimConfig:
    """The ``SimConfig`` of a preset, with keyword overrides, validated."""
    missing = f"sim preset {preset!r} is unknown: accepted {available_presets()}"
    values = option_values("sim", preset, unknown=missing)
    unknown = set(overrides) - set(SimConfig.__dataclass_fields__)
    if unknown:
        raise ConfigError(
            f"sim keys {sorted(unknown)} are unknown: accepted {sorted(SimConfig.__dataclass_fields__)}"
        )
    values.update(overrides)
    # The schema's own loader, as composition uses: the same type conversion and checks.
    return build_schema(SimConfig, values)


def available_states() -> list[str]:
    """Names of the ``conf/state/*.yaml`` presets (the user's and the package's)."""
    return list(option_files("state"))


def resolve_state(state: str | list[str] | StateConfig) -> StateConfig:
    """A ``StateConfig`` from a preset name, an explicit feature list, or itself."""
    if isinstance(state, StateConfig):
        return state
    if isinstance(state, str):
        unknown = f"state={state!r} is unknown: accepted {available_states()}"
        return build_schema(StateConfig, option_values("state", state, unknown=unknown))
    return StateConfig(name="custom", features=list(state))


def load_option(group: str, option: str) -> Any:
    """The typed schema object of ``conf/<group>/<option>.yaml`` (for a group with one
    schema per option, e.g. ``load_option("algo", "bptt")``)."""
    key, schemas = GROUP_OPTIONS[group]
    unknown = f"{group}={option} is unknown: accepted {group}={{{','.join(schemas)}}}"
    if option not in schemas:
        raise ConfigError(unknown)
    return build_schema(schemas[option], option_values(group, option, unknown=unknown))
