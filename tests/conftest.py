"""Shared fixtures: one torch thread per test process, small configs."""

from __future__ import annotations

import pytest
import torch

from mu2e_ablate.config.presets import load_sim_config

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def sim_cfg():
    return load_sim_config("mu2e")
