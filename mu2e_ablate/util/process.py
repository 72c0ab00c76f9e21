"""Process-wide settings, made once by each entry point (the CLI, a Hydra job, the tests).

Library code changes no global state; these are the settings every process of the
project runs with, set where a process starts.
"""

from __future__ import annotations

import torch


def configure_process() -> None:
    """One torch thread, and no argument checks in ``torch.distributions``.

    - One thread per process: parallel jobs (joblib, SLURM, Ray, Optuna workers) share the
      cores without oversubscription.
    - SB3 builds a Gaussian for every rollout step and minibatch; checking its arguments
      costs time at each of them and changes no value. A non-finite action is still caught
      where it matters: the env refuses a non-finite command (``NonFiniteError``).
    """
    torch.set_num_threads(1)
    torch.distributions.Distribution.set_default_validate_args(False)
