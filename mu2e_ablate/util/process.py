"""Process-wide settings, made once by each entry point (the CLI, a Hydra job, the tests).

Library code changes no global state; these are the settings every process of the
project runs with, set where a process starts.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType


def configure_process() -> None:
    """One torch thread, and no argument checks in ``torch.distributions``, from the moment
    torch is imported (now, if it already is); JAX on one CPU thread (``configure_jax``).

    - One thread per process: parallel jobs (joblib, SLURM, Ray, Optuna workers) share the
      cores without oversubscription.
    - SB3 builds a Gaussian for every rollout step and minibatch; checking its arguments
      costs time at each of them and changes no value. A non-finite action is still caught
      where it matters: the env refuses a non-finite command (``NonFiniteError``).

    torch is not imported here: its import is ~1.5 s of CPU, and a command that only checks
    its input (a typo'd override, ``--help``) or reads records never needs it.
    """
    configure_jax()  # before anything imports jax (agents.sbx_backend does when asked)
    torch = sys.modules.get("torch")
    if torch is not None:
        configure_torch(torch)
    elif not any(isinstance(f, _ConfigureTorchOnImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _ConfigureTorchOnImport())


def configure_torch(torch: ModuleType) -> None:
    """The settings of ``configure_process`` applied to the imported ``torch``."""
    torch.set_num_threads(1)
    torch.distributions.Distribution.set_default_validate_args(False)


class _ConfigureTorchOnImport(importlib.abc.MetaPathFinder):
    """Finds ``torch`` as the other finders do and has ``configure_torch`` run as soon as its
    module has executed, before the importer gets it; then leaves ``sys.meta_path``. Only
    an import that executes torch makes it leave: a probe (``importlib.util.find_spec``, as
    some packages make) or a failed import leaves it in place for the real one."""

    def __init__(self) -> None:
        self._finding = False

    def find_spec(
        self,
        fullname: str,
        path: Sequence[str] | None,
        target: ModuleType | None = None,
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname != "torch" or self._finding:
            return None
        self._finding = True  # the other finders answer the find below
        try:
            spec = importlib.util.find_spec(fullname)
        finally:
            self._finding = False
        if spec is not None and spec.loader is not None:
            execute = spec.loader.exec_module

            def exec_module(module: ModuleType) -> None:
                execute(module)
                if self in sys.meta_path:
                    sys.meta_path.remove(self)
                configure_torch(module)

            spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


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
