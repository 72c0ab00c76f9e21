"""The Hydra application behind ``python -m mu2e_ablate``: thin, it only calls ``run``."""

from __future__ import annotations

import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from mu2e_ablate.config.schema import register_configs, to_run_config
from mu2e_ablate.experiment.locks import RunLocked
from mu2e_ablate.config.paths import CONF_DIR
from mu2e_ablate.experiment.run import RunFailed, run

register_configs()


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def app(cfg: DictConfig) -> float:
    """Run one configured job; returns the metric a sweeper would optimise."""
    try:
        return run(to_run_config(cfg))
    except (RunFailed, RunLocked) as err:
        # The record says "failed" with the traceback; the user gets one line. In a sweep
        # the other jobs go on and the sweep reports the failures at its end.
        print(f"mu2e-ablate: error: {err}", file=sys.stderr, flush=True)
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            return float("nan")
        raise SystemExit(1) from None
