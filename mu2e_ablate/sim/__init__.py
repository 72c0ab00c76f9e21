"""Spill simulation: disturbances, the reduced differentiable model, and its presets.

``load_sim_config("mu2e")`` reads ``conf/sim/mu2e.yaml`` (the same file Hydra composes),
so the gymnasium environment and the Hydra app share one source of truth per parameter.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from mu2e_ablate.config.schema import ConfigError, SimConfig
from mu2e_ablate.config.paths import CONF_DIR
from mu2e_ablate.sim.disturbance import Disturbance, Episode, draw_disturbance
from mu2e_ablate.sim.reduced import ReducedSpillModel, SpillState

__all__ = [
    "Disturbance",
    "make_model",
    "Episode",
    "ReducedSpillModel",
    "SpillState",
    "available_presets",
    "draw_disturbance",
    "load_sim_config",
]


def make_model(cfg: SimConfig, device=None):
    """The simulator of ``cfg.backend``: ``ReducedSpillModel`` or ``TrackingSpillModel``."""
    if cfg.backend == "tracking":
        from mu2e_ablate.sim.tracking import TrackingSpillModel

        return TrackingSpillModel(cfg, device)
    return ReducedSpillModel(cfg, device)


def available_presets() -> list[str]:
    """Names of the ``conf/sim/*.yaml`` presets."""
    return sorted(p.stem for p in (CONF_DIR / "sim").glob("*.yaml"))


def _load_preset(name: str) -> dict[str, Any]:
    path = CONF_DIR / "sim" / f"{name}.yaml"
    if not path.is_file():
        raise ConfigError(f"sim preset {name!r} is unknown: accepted {available_presets()}")
    node = OmegaConf.to_container(OmegaConf.load(path))
    assert isinstance(node, dict)
    merged: dict[str, Any] = {}
    own = {k: v for k, v in node.items() if k != "defaults"}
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
    return SimConfig(**values)
