"""Named state-feature sets of ``conf/state/*.yaml``, readable without Hydra."""

from __future__ import annotations

from omegaconf import OmegaConf

from mu2e_ablate.config.schema import ConfigError, StateConfig
from mu2e_ablate.config.paths import CONF_DIR


def available_states() -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / "state").glob("*.yaml"))


def resolve_state(state: str | list[str] | StateConfig) -> StateConfig:
    """A ``StateConfig`` from a preset name, an explicit feature list, or itself."""
    if isinstance(state, StateConfig):
        return state
    if isinstance(state, str):
        path = CONF_DIR / "state" / f"{state}.yaml"
        if not path.is_file():
            raise ConfigError(f"state={state!r} is unknown: accepted {available_states()}")
        node = OmegaConf.to_container(OmegaConf.load(path))
        assert isinstance(node, dict)
        return StateConfig(name=str(node.get("name", state)), features=list(node["features"]))
    return StateConfig(name="custom", features=list(state))
