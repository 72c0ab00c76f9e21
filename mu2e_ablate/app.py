"""The Hydra application behind ``python -m mu2e_ablate``: thin, it only calls ``run``."""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from mu2e_ablate.config import register_configs, to_run_config
from mu2e_ablate.paths import CONF_DIR
from mu2e_ablate.run import RunFailed, run

register_configs()


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def app(cfg: DictConfig) -> float:
    """Run one configured job; returns the metric a sweeper would optimise."""
    try:
        return run(to_run_config(cfg))
    except RunFailed as err:
        # The record says "failed" with the traceback; the user gets one line.
        print(f"mu2e-ablate: error: {err}", file=sys.stderr)
        raise SystemExit(1) from None
