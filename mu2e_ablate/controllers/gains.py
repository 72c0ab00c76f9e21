"""Gains files of the tuned PID and PID+R baselines, keyed by everything their tuning reads.

A gains file holds the gains and how they were found, with the hash of the simulator
config (``sim_hash``). Every read checks that hash against the run's simulator, so gains
tuned on one preset are never used on another. ``pid=gradient`` files are tuned on first
use and named by the hash of what the tuning reads (``tuning_key``): the simulator, the
start gains and tuning settings of ``pid``, the setting seeds and the code fingerprint; so
a run with ``pid.tune_iterations=4`` never uses gains tuned with 3, and a code change tunes
anew. A named file (``pid=optuna``'s study result, or ``pid.gains_file=PATH``) is refused
with one line when its simulator hash differs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import yaml

from mu2e_ablate.config.schema import RunConfig, SimConfig
from mu2e_ablate.controllers.linear import LinearController
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.controllers.pid_weights import pid_feature_weights
from mu2e_ablate.controllers.tuning import tune_pid_gradient
from mu2e_ablate.errors import GainsError
from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.progress import Progress, progress_bar
from mu2e_ablate.util.provenance import code_fingerprint, stable_hash, utc_now, versions


def sim_hash(sim: SimConfig) -> str:
    """10-hex-digit hash of a simulator config: gains files are valid for this hash only."""
    return stable_hash(asdict(sim), 10)


def tuning_key(run: RunConfig) -> str:
    """10-hex-digit hash of what the PID's gradient tuning reads: the simulator, the start
    gains and tuning settings (``pid.kp`` ... ``pid.tune_lr``), the setting seeds it tunes
    over, and the code fingerprint."""
    pid = {k: v for k, v in asdict(run.pid).items() if not k.startswith("pidr_")}
    return stable_hash(
        {
            "sim": asdict(run.sim),
            "pid": pid,
            "seeds": list(run.eval.setting_seeds),
            "code": code_fingerprint(),
        },
        10,
    )


def gains_path(run: RunConfig) -> Path:
    """Gains file of the run (see ``PidConfig.gains_file``): a named file, or the one of its
    ``tuning_key``."""
    if run.pid.gains_file != "auto":
        return Path(run.pid.gains_file)
    return Path(run.results_dir) / "pid" / f"{run.sim.name}-{tuning_key(run)}.yaml"


def write_gains(path: Path, gains: PidGains, meta: dict[str, Any]) -> None:
    """Write a gains file atomically (temp file + rename)."""
    write_text_atomic(path, yaml.safe_dump({"gains": asdict(gains), **meta}, sort_keys=False))


def read_gains(path: Path, sim: SimConfig | None = None) -> tuple[PidGains, dict[str, Any]]:
    """Read a gains file; with ``sim``, refuse one tuned for another simulator.

    Raises:
        GainsError: the file is missing, corrupt, or its ``sim_hash`` is not ``sim``'s.
    """
    if not path.is_file():
        raise GainsError(
            f"PID gains file {path} does not exist: run the study that writes it (make tune) or use pid=gradient"
        )
    try:
        data = yaml.safe_load(path.read_text())
        gains = PidGains(**{k: float(data["gains"][k]) for k in ("kp", "ki", "kd")})
    except Exception as err:
        raise GainsError(
            f"PID gains file {path} is corrupt ({type(err).__name__}); delete it, then rerun (pid=gradient tunes it anew)"
        ) from None
    if sim is not None and data.get("sim_hash") != sim_hash(sim):
        tuned_for = (data.get("sim") or {}).get("name", "an unknown simulator")
        raise GainsError(
            f"PID gains file {path} was tuned for another simulator ({tuned_for}, hash {data.get('sim_hash')}; "
            f"this run: {sim.name}, hash {sim_hash(sim)}): tune for this simulator (make tune "
            f"OVERRIDES='sim={sim.name}') or use pid=gradient"
        )
    return gains, data


def _show_sdf(bar: Progress) -> Callable[[int, float], None]:
    """Progress callback of a gradient tuning: one unit per iteration, the SDF beside it."""
    return lambda it, value: bar.update(1, sdf=f"{value:.4f}")


def _stamp(run: RunConfig) -> dict[str, Any]:
    """What every tuned-gains file records of its making: simulator hash, versions, time."""
    return {
        "sim_hash": sim_hash(run.sim),
        "tuning_key": tuning_key(run),
        "versions": versions(),
        "created": utc_now(),
    }


def tune_and_write(run: RunConfig, show_progress: bool = True) -> tuple[PidGains, dict[str, Any]]:
    """Gradient-tune the PID on the run's simulator and write the gains file."""
    start = PidGains(run.pid.kp, run.pid.ki, run.pid.kd)
    with progress_bar(run.pid.tune_iterations + 1, "tune PID", show_progress) as bar:
        result = tune_pid_gradient(
            run.sim,
            start,
            run.eval.setting_seeds,
            run.pid.tune_episodes,
            run.pid.tune_iterations,
            run.pid.tune_lr,
            progress=_show_sdf(bar),
        )
    meta = {
        "method": "gradient",
        "tuning_sdf_start": result.start_sdf,
        "tuning_sdf": result.tuned_sdf,
        "setting_seeds": list(run.eval.setting_seeds),
        "tune_episodes": run.pid.tune_episodes,
        "tune_iterations": run.pid.tune_iterations,
        "start_gains": asdict(start),
        "sim": asdict(run.sim),
        **_stamp(run),
    }
    path = gains_path(run)
    write_gains(path, result.gains, meta)
    return result.gains, meta


def tuned_gains(run: RunConfig, show_progress: bool = True) -> PidGains:
    """The run's tuned PID gains: read from the gains file; ``auto`` files are tuned first
    when missing."""
    path = gains_path(run)
    if run.pid.gains_file == "auto" and not path.is_file():
        return tune_and_write(run, show_progress)[0]
    return read_gains(path, run.sim)[0]


PIDR_STATE = "pid_act_res"
"""State preset of the PID+R baseline: P, I, D, Act and the resonators at the mains harmonics."""


def pidr_path(run: RunConfig) -> Path:
    """PID+R weights file of everything its tuning reads: the simulator, the PID it starts
    from, the ``pid.pidr_*`` settings, the resonator state, the setting seeds and the code."""
    from mu2e_ablate.config.presets import resolve_state

    # The PID it starts from: a tuned file by its key, a named file by the gains in it.
    start = (
        tuning_key(run)
        if run.pid.gains_file == "auto"
        else asdict(read_gains(gains_path(run), run.sim)[0])
    )
    key = stable_hash(
        {
            "sim": asdict(run.sim),
            "pid": asdict(run.pid),
            "start": start,
            "state": asdict(resolve_state(PIDR_STATE)),
            "seeds": list(run.eval.setting_seeds),
            "code": code_fingerprint(),
        },
        10,
    )
    return Path(run.results_dir) / "pid" / f"pidr-{run.sim.name}-{key}.yaml"


def tuned_pidr(run: RunConfig, show_progress: bool = True) -> LinearController:
    """The PID+R baseline of the run's simulator: read, or gradient-tuned over every setting
    seed on the tuning spills from the tuned PID (resonator weights 0) and written."""
    from mu2e_ablate.config.presets import resolve_state
    from mu2e_ablate.controllers.tuning import tune_linear_gradient
    from mu2e_ablate.task.features import resonator_bank

    state = resolve_state(PIDR_STATE)
    bank = resonator_bank(state, run.sim)
    path = pidr_path(run)
    if path.is_file():
        try:
            data = yaml.safe_load(path.read_text())
            weights, bias = [float(w) for w in data["weights"]], float(data["bias"])
        except Exception as err:
            raise GainsError(
                f"PID+R weights file {path} is corrupt ({type(err).__name__}); delete it and rerun (it is tuned anew)"
            ) from None
    else:
        gains = tuned_gains(run, show_progress)
        start = pid_feature_weights(gains, state.features, bank)
        with progress_bar(run.pid.pidr_iterations + 1, "tune PID+R", show_progress) as bar:
            weights, bias, start_sdf, best_sdf = tune_linear_gradient(
                run.sim,
                state.features,
                bank,
                start,
                run.eval.setting_seeds,
                run.pid.tune_episodes,
                run.pid.pidr_iterations,
                run.pid.pidr_lr,
                progress=_show_sdf(bar),
            )
        meta = {
            "method": "gradient",
            "state": asdict(state),
            "tuning_sdf_start": start_sdf,
            "tuning_sdf": best_sdf,
            "pid_gains": asdict(gains),
            **_stamp(run),
        }
        write_text_atomic(
            path, yaml.safe_dump({"weights": weights, "bias": bias, **meta}, sort_keys=False)
        )
    return LinearController(torch.tensor(weights), torch.tensor(bias), state.features, bank)
