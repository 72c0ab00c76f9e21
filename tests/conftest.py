"""Shared fixtures: the process settings of every entry point, small configs."""

from __future__ import annotations

import pytest

from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.util.process import configure_process

configure_process()  # as every entry point of the project does


@pytest.fixture(scope="session")
def sim_cfg():
    return load_sim_config("mu2e")
