"""Process-wide settings, made once by each entry point (the CLI, a Hydra job, the tests).

Library code changes no global state; these are the settings every process of the
project runs with, set where a process starts.
"""

from __future__ import annotations

import os
from pathlib import Path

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
    configure_jax()  # before anything imports jax (agents.sbx_backend does when asked)


JAX_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
"""XLA's flags for one CPU thread per process (its Eigen pool and intra-op parallelism)."""


def configure_jax() -> None:
    """JAX on the CPU with one thread, as torch (``configure_process``): parallel jobs of an
    ``algo.backend=sbx`` sweep share the cores without oversubscription. XLA reads these when
    its CPU backend starts, so this runs in the job process before jax is imported; a
    user's own ``XLA_FLAGS`` are kept, and a ``JAX_PLATFORMS`` already set wins."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    # XLA's compiled updates kept on disk: the next run (another seed, another worker) of the
    # same shapes loads them instead of compiling again (the same executable, the same values)
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mu2e-ablate" / "jax"
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {JAX_ONE_THREAD}".strip()
