"""Named presets of ``conf/sim`` and ``conf/state``, readable without Hydra (the gymnasium
env and the tests build configs from them; composing inside a running Hydra job would
reset Hydra's global state). A preset is looked up as Hydra looks it up: the user's conf
dir first, then the package's (``config.paths.option_file``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.paths import option_file, option_files
from mu2e_ablate.config.schema import SimConfig, StateConfig, build_schema


def available_presets() -> list[str]:
    """Names of the ``conf/sim/*.yaml`` presets (the user's and the package's)."""
    return list(option_files("sim"))


OptionFinder = Callable[[str, str], Path | None]
"""(group, option) -> its YAML file, None when there is none."""


def option_values(group: str, option: str, find: OptionFinder = option_file) -> dict[str, Any]:
    """The keys ``conf/<group>/<option>.yaml`` sets, with the options of the same group that
    its defaults list names merged in as Hydra merges them (in list order, ``_self_`` last
    unless placed); the schema entries (``ppo_schema``) and overrides skipped. ``find``
    looks a file up (by default the user's conf dir first, as Hydra does).

    Raises:
        ConfigError: ``group=option`` has no file.
    """
    path = find(group, option)
    if path is None or not path.is_file():
        raise ConfigError(f"{group}={option} has no file conf/{group}/{option}.yaml")
    node = OmegaConf.to_container(OmegaConf.load(path))
    node = node if isinstance(node, dict) else {}
    own = {str(k): v for k, v in node.items() if k != "defaults"}
    entries = node.get("defaults", [])
    merged: dict[str, Any] = {}
    for entry in entries:
        if entry == "_self_":
            merged.update(own)
        elif isinstance(entry, str):
            base = find(group, Path(entry).name)
            if base is not None and base.is_file():  # else a schema entry, not an option
                merged.update(option_values(group, Path(entry).name, find))
    if "_self_" not in entries:
        merged.update(own)
    return merged


def _load_preset(name: str) -> dict[str, Any]:
    if option_file("sim", name) is None:
        raise ConfigError(f"sim preset {name!r} is unknown: accepted {available_presets()}")
    return option_values("sim", name)


def load_sim_config(preset: str = "mu2e", **overrides: Any) -> SimConfig:
    """The ``SimConfig`` of a preset, with keyword overrides, validated."""
    values = _load_preset(preset)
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
        if option_file("state", state) is None:
            raise ConfigError(f"state={state!r} is unknown: accepted {available_states()}")
        return build_schema(StateConfig, option_values("state", state))
    return StateConfig(name="custom", features=list(state))


def load_option(group: str, option: str) -> Any:
    """The typed schema object of ``conf/<group>/<option>.yaml`` (for a group with one
    schema per option, e.g. ``load_option("algo", "bptt")``)."""
    from mu2e_ablate.config.schema import GROUP_OPTIONS

    key, schemas = GROUP_OPTIONS[group]
    if option_file(group, option) is None or option not in schemas:
        raise ConfigError(f"{group}={option} is unknown: accepted {group}={{{','.join(schemas)}}}")
    return build_schema(schemas[option], option_values(group, option))
