"""Named presets of ``conf/sim`` and ``conf/state``, readable without Hydra (the gymnasium
env and the tests build configs from them; composing inside a running Hydra job would
reset Hydra's global state). A preset is looked up as Hydra looks it up: the user's conf
dir first, then the package's (``config.paths.option_file``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.paths import option_file, option_files
from mu2e_ablate.config.schema import SimConfig, StateConfig, build_schema


def available_presets() -> list[str]:
    """Names of the ``conf/sim/*.yaml`` presets (the user's and the package's)."""
    return list(option_files("sim"))


def _load_preset(name: str) -> dict[str, Any]:
    path = option_file("sim", name)
    if path is None or not path.is_file():
        raise ConfigError(f"sim preset {name!r} is unknown: accepted {available_presets()}")
    node = OmegaConf.to_container(OmegaConf.load(path))
    assert isinstance(node, dict)
    merged: dict[str, Any] = {}
    own = {str(k): v for k, v in node.items() if k != "defaults"}
    # Hydra-style defaults list within the group: base presets first, then _self_.
    for entry in node.get("defaults", ["_self_"]):
        if entry == "_self_":
            merged.update(own)
        else:
            merged.update(_load_preset(Path(str(entry)).name))
    if "_self_" not in node.get("defaults", ["_self_"]):
        merged.update(own)
    return merged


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
        path = option_file("state", state)
        if path is None or not path.is_file():
            raise ConfigError(f"state={state!r} is unknown: accepted {available_states()}")
        node = OmegaConf.to_container(OmegaConf.load(path))
        assert isinstance(node, dict)
        return build_schema(StateConfig, {str(k): v for k, v in node.items() if k != "defaults"})
    return StateConfig(name="custom", features=list(state))


def load_option(group: str, option: str) -> Any:
    """The typed schema object of ``conf/<group>/<option>.yaml`` (for a group with one
    schema per option, e.g. ``load_option("algo", "bptt")``)."""
    from mu2e_ablate.config.schema import GROUP_OPTIONS

    key, schemas = GROUP_OPTIONS[group]
    path = option_file(group, option)
    if path is None or not path.is_file() or option not in schemas:
        raise ConfigError(f"{group}={option} is unknown: accepted {group}={{{','.join(schemas)}}}")
    node = OmegaConf.to_container(OmegaConf.load(path))
    assert isinstance(node, dict)
    return build_schema(schemas[option], {str(k): v for k, v in node.items() if k != "defaults"})
