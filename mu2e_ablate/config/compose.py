"""Compose and validate a run's config from command-line overrides, with one-line errors.

Hydra's own messages for a bad override span several lines and mention its search path;
users need the key and what would be accepted. ``compose_run`` composes with Hydra's
compose API (the same config tree as ``python -m mu2e_ablate``), then checks types and
ranges, and turns every failure into a ``ConfigError`` with one line.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from mu2e_ablate.config.paths import CONF_DIR
from mu2e_ablate.config.schema import ConfigError, RunConfig, register_configs, to_run_config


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
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose("config", overrides=rest)
    except Exception:
        return None


MOVED_KEYS = {"algo.iterations": "train.bptt_steps", "algo.spills": "train.bptt_spills"}
"""Keys that were renamed: an override of the old name is refused with the new one named."""


def explain(err: Exception, overrides: Sequence[str]) -> ConfigError:
    """A one-line ``ConfigError`` for a Hydra/OmegaConf composition failure."""
    if isinstance(err, ConfigError):
        return err
    if isinstance(err, MissingConfigException):
        options = sorted(o for o in (err.options or []) if not o.endswith("_schema"))
        group = (err.missing_cfg_file or "").split("/")[0]
        given = next((o for o in overrides if o.split("=")[0].lstrip("+~") == group), group)
        return ConfigError(f"{given} is unknown: accepted {group}={{{','.join(options)}}}")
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
            wanted = "an integer (digits: 1000000, not 1e6)"
        return ConfigError(f"{override} is invalid: accepted {wanted}")
    if isinstance(cause, OmegaConfBaseException):
        detail = str(cause).splitlines()[0]
        return ConfigError(f"{message}: {detail}")
    return ConfigError(message)


def compose_run(overrides: Sequence[str] = ()) -> tuple[DictConfig, RunConfig]:
    """Compose ``conf/config.yaml`` with ``overrides``; returns (DictConfig, typed RunConfig)."""
    register_configs()
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", overrides=list(overrides))
        return cfg, to_run_config(cfg)
    except (
        ConfigCompositionException,
        MissingConfigException,
        OmegaConfBaseException,
        ConfigError,
    ) as err:
        raise explain(err, overrides) from None
