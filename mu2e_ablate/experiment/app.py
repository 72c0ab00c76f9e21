"""The Hydra application behind ``mu2e-ablate run``: thin, it only calls ``run``.

Its config tree is the package's ``conf/`` with the user's conf dir searched first
(``config.paths.UserConfSearchPath``), registered with the schemas by ``config.compose.register``
before the app starts, as before every composition, so a run composes exactly what
``compose_run`` validated beforehand.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from unittest.mock import patch

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from mu2e_ablate.config.compose import register
from mu2e_ablate.config.paths import CONF_DIR, CONF_ENV, user_conf_dir
from mu2e_ablate.config.schema import to_run_config
from mu2e_ablate.errors import RunFailed
from mu2e_ablate.experiment.locks import RunLocked
from mu2e_ablate.experiment.run import run
from mu2e_ablate.util.process import configure_process
from mu2e_ablate.util.redact import redact, redacted_output


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def app(cfg: DictConfig) -> float:
    """Run one configured job; returns the metric a sweeper would optimise."""
    # A job is an entry point of its own (a joblib, SLURM or Ray worker process), whose
    # output shows no storage password either (util.redact).
    configure_process()
    with redacted_output():
        return _job(cfg)


def _job(cfg: DictConfig) -> float:
    try:
        return run(to_run_config(cfg))
    except RunLocked as err:
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            # Not this sweep's failure: the sweep's report says at its end whether the
            # other process finished the run (done) or not (missing, exit code 1).
            print(f"mu2e-ablate: warning: {err}", file=sys.stderr, flush=True)
            return float("nan")
        print(f"mu2e-ablate: error: {err}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    except RunFailed as err:
        # The record says "failed" with the traceback; the user gets one line. In a sweep
        # the other jobs go on and the sweep reports the failures at its end.
        print(f"mu2e-ablate: error: {err}", file=sys.stderr, flush=True)
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            return float("nan")
        # SystemExit passes through Hydra's error reporting (it would print a traceback
        # for an ordinary exception); ``launch`` turns it back into an exit code.
        raise SystemExit(1) from None


@contextmanager
def _hydra_argv(args: Sequence[str]) -> Iterator[None]:
    """Hydra's decorated main reads its overrides from ``sys.argv`` only; hand them over
    for the call and put the caller's ``sys.argv`` back afterwards."""
    saved = sys.argv
    sys.argv = [saved[0] if saved else "mu2e-ablate", *args]
    try:
        yield
    finally:
        sys.argv = saved


@contextmanager
def _pinned_user_conf() -> Iterator[None]:
    """``MU2E_CONF_DIR`` set to the user's conf dir found now (``./conf``) for the call, so
    a launcher's workers, which read presets outside Hydra (a ceiling's ``algo=bptt``, the
    PID+R state), find the same tree whatever their working directory; restored afterwards."""
    user, saved = user_conf_dir(), os.environ.get(CONF_ENV)
    if user is not None:
        os.environ[CONF_ENV] = str(user)
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(CONF_ENV, None)
        else:
            os.environ[CONF_ENV] = saved


def _compositions_spared(args: Sequence[str], multirun: bool, composed: bool) -> ExitStack:
    """Two compositions Hydra makes beyond the one that runs a job, spared for the call
    (``patch.object`` puts Hydra's own methods back on every exit path):

    - its basic sweeper composes every job of a batch before launching it, to fail early
      (its comment: "This can be a bit slow for large jobs"). With ``composed`` (a sweep's
      launches: ``plan_sweep`` and ``ceiling_launches`` composed and checked every job; the
      ``sweep_id=<hex>`` a launch adds is a plain value of a string key) that would be a
      second composition of each job before the launcher's;
    - its app composes the whole config once before the run only to read ``hydra.mode``
      (``Hydra.get_mode``: None unless a config sets it), then takes the mode from ``-m``. No
      conf of the package sets it: without a ``hydra.mode`` override in ``args`` the answer is
      None without that composition, a third of a single run's. (A user's conf that set
      ``hydra.mode`` would no longer be read: the mode is ``-m``'s, as the CLI says.)
    """
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra._internal.hydra import Hydra

    stack = ExitStack()
    if composed and multirun:
        stack.enter_context(
            patch.object(BasicSweeper, "validate_batch_is_legal", lambda self, batch: None)
        )
    if not any(a.lstrip("+~").startswith("hydra.mode") for a in args):
        stack.enter_context(
            patch.object(Hydra, "get_mode", lambda self, config_name, overrides: None)
        )
    return stack


def launch(args: Sequence[str], multirun: bool, composed: bool = False) -> int:
    """Run the Hydra app on ``args`` (``-m``: through the configured launcher); exit code.
    ``composed``: every job of the multirun has been composed and checked by the caller."""
    register()  # the schemas, and the plugins an earlier launch's job in this process reset
    # Hydra sees no storage password: not its multirun.yaml, a job's config, nor its line
    # "Error executing job with overrides: [...]". No job opens ``tune.storage`` (``optuna``
    # does, in its own process), and ``tune`` is no part of a run's identity.
    args = [redact(a) for a in args]
    with (
        _pinned_user_conf(),
        _compositions_spared(args, multirun, composed),
        _hydra_argv(["-m", *args] if multirun else list(args)),
    ):
        try:
            app()
        except SystemExit as stop:
            return stop.code if isinstance(stop.code, int) else 1
    return 0
