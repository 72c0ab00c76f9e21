"""Where the configuration files are: the package's own tree, and a project's, searched first.

The package ships ``conf/`` (Hydra's config tree: ``config.yaml`` and its groups) and
``sweeps/`` (the named sweeps). A project adds its own rows without editing the package:
``conf/<group>/NAME.yaml`` and ``sweeps/NAME.yaml`` in the working directory, or in the
directories that ``MU2E_CONF_DIR`` and ``MU2E_SWEEPS_DIR`` name, are searched before the
package's, so ``conf/experiment/my_row.yaml`` runs as ``experiment=my_row``. A user's file
named as a package option shadows it (user first, as Hydra reads a search path: the first
directory that holds ``group/NAME.yaml`` wins); ``--help`` marks the user's options and
the package options they shadow.

The user's conf dir joins Hydra's search path through a ``SearchPathPlugin``
(``UserConfSearchPath``), registered once per process by ``register_user_conf``: every
composition then sees the same tree (``compose_run``, the Hydra app of ``mu2e-ablate run``,
and a launcher's workers, which receive the search path inside Hydra's config loader).
``option_file`` gives the same answer to the readers that bypass Hydra
(``config.presets``). ``hydra.searchpath`` would not do: Hydra appends its entries after
the primary config's directory (``ConfigLoaderImpl._process_config_searchpath``), so a
user's option could add to the package's but never shadow one.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml
from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

from mu2e_ablate.config.bounds import ConfigError, shown
from mu2e_ablate.util.provenance import PACKAGE_DIR

CONF_DIR = PACKAGE_DIR / "conf"
"""Hydra config tree (``conf/config.yaml`` and its groups)."""
SWEEPS_DIR = PACKAGE_DIR / "sweeps"
"""Named sweeps (``sweeps/<name>.yaml``)."""
PRIMARY_CONFIG = "config"
"""Name of the primary config, ``conf/config.yaml``: always the package's."""

CONF_ENV, SWEEPS_ENV = "MU2E_CONF_DIR", "MU2E_SWEEPS_DIR"
"""Environment variables naming a user's conf and sweeps directories (default: ``./conf``
and ``./sweeps`` of the working directory, when they exist)."""


def _user_dir(env: str, default: str, package_dir: Path) -> Path | None:
    """The directory ``$env`` names (it must exist), else ``./default`` when it is a
    directory; absolute. None when there is none, or when it is the package's own."""
    value = os.environ.get(env, "")
    if value:
        path = Path(value).expanduser()
        if not path.is_dir():
            raise ConfigError(
                f"{env}={shown(value, 200)} is invalid: it names no directory; accepted an "
                f"existing directory, or {env} unset (./{default} is used when it exists)"
            )
    else:
        try:
            path = Path.cwd() / default
        except OSError:  # the working directory was removed
            return None
        if not path.is_dir():
            return None
    path = path.resolve()
    return None if path == package_dir else path


def user_conf_dir() -> Path | None:
    """The user's config tree: ``$MU2E_CONF_DIR``, else ``./conf``; None when neither.

    Raises:
        ConfigError: ``MU2E_CONF_DIR`` names no directory, or the user's tree holds a
            ``config.yaml``, which would replace the package's primary config (and with it
            every default): a conf dir of some other Hydra project, most likely.
    """
    path = _user_dir(CONF_ENV, "conf", CONF_DIR)
    if path is not None and (path / f"{PRIMARY_CONFIG}.yaml").exists():
        raise ConfigError(
            f"{shown(str(path / PRIMARY_CONFIG), 200)}.yaml would replace mu2e-ablate's primary "
            f"config: accepted a conf dir of group directories only (experiment/NAME.yaml, "
            f"sim/NAME.yaml, ...); rename that file, or set {CONF_ENV} to another directory"
        )
    return path


def user_sweeps_dir() -> Path | None:
    """The user's named sweeps: ``$MU2E_SWEEPS_DIR``, else ``./sweeps``; None when neither.

    Raises:
        ConfigError: ``MU2E_SWEEPS_DIR`` names no directory.
    """
    return _user_dir(SWEEPS_ENV, "sweeps", SWEEPS_DIR)


def conf_dirs() -> list[Path]:
    """The config trees in search order: the user's (if any), then the package's."""
    user = user_conf_dir()
    return [user, CONF_DIR] if user is not None else [CONF_DIR]


def sweeps_dirs() -> list[Path]:
    """The named-sweep directories in search order: the user's (if any), then the package's."""
    user = user_sweeps_dir()
    return [user, SWEEPS_DIR] if user is not None else [SWEEPS_DIR]


def _yaml_files(directories: list[Path]) -> dict[str, Path]:
    """Name -> file of the ``*.yaml`` files of ``directories``, the first directory's file
    where two hold one name; sorted by name."""
    found: dict[str, Path] = {}
    for directory in directories:
        try:
            paths = sorted(directory.glob("*.yaml")) if directory.is_dir() else []
        except OSError:  # a name the OS refuses (too long): no such directory
            paths = []
        for path in paths:
            found.setdefault(path.stem, path)
    return dict(sorted(found.items()))


def option_files(group: str) -> dict[str, Path]:
    """Option -> file of config group (or ``conf/`` directory) ``group``, user first."""
    return _yaml_files([d / group for d in conf_dirs()])


def option_file(group: str, option: str) -> Path | None:
    """The file of ``group=option`` as Hydra finds it (user first); None when there is none."""
    return option_files(group).get(option)


def sweep_files() -> dict[str, Path]:
    """Named sweep -> file, user first."""
    return _yaml_files(sweeps_dirs())


def config_groups() -> dict[str, str | None]:
    """The config groups of the package's primary config, each with its default option
    (None: chosen only when asked, as ``experiment``), from its defaults list; Hydra's own
    groups (``hydra/...``) and the schema (``run_schema``) left out. A directory of ``conf/``
    not named there (``conf/shift/``) is no config group."""
    primary = yaml.safe_load((CONF_DIR / f"{PRIMARY_CONFIG}.yaml").read_text()) or {}
    groups: dict[str, str | None] = {}
    for entry in primary.get("defaults", []):
        if isinstance(entry, dict):
            for key, value in entry.items():
                name = str(key).removeprefix("override ").strip()
                if not name.startswith("hydra"):
                    groups[name] = None if value is None else str(value)
    return groups


USER_PROVIDER = "mu2e-ablate user conf"
"""Provider name of the user's conf dir in Hydra's search path (``--info searchpath``)."""


class UserConfSearchPath(SearchPathPlugin):
    """Puts the user's conf dir (``user_conf_dir``) into Hydra's search path just before
    the primary config's directory, so its options are found first. Hydra calls it each
    time it builds a search path, so the working directory and ``MU2E_CONF_DIR`` are read
    at composition time."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        user = user_conf_dir()
        if user is not None:
            search_path.prepend(USER_PROVIDER, str(user), anchor="main")


def register_user_conf() -> None:
    """Register ``UserConfSearchPath`` with Hydra's plugins (idempotent, cheap): Hydra's own
    manual registration, as its discovery scans only the ``hydra_plugins`` package.

    Called before each composition, not once: a launcher's job (joblib's, submitit's)
    restores Hydra's singletons with ``Singleton.set_state``, which rebuilds the plugin
    registry from that scan alone, so a registration does not survive a job run in this
    process (joblib with one job runs it here). A job's own config is composed by the
    config loader it was handed, whose search path already holds the user's conf dir.
    """
    from hydra.core.plugins import Plugins

    Plugins.instance().register(UserConfSearchPath)
