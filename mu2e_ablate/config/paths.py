"""Locations of the configuration files shipped inside the package."""

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent.parent
CONF_DIR = PACKAGE_DIR / "conf"
"""Hydra config tree (``conf/config.yaml`` and its groups)."""
SWEEPS_DIR = PACKAGE_DIR / "sweeps"
"""Named sweeps (``sweeps/<name>.yaml``)."""
