"""The tuned PID baseline of a run: find its gains file, or tune and write it."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from mu2e_ablate.config.schema import RunConfig, SimConfig
from mu2e_ablate.controllers.pid import PidGains, read_gains, write_gains
from mu2e_ablate.controllers.tuning import tune_pid_gradient
from mu2e_ablate.util.progress import progress_bar
from mu2e_ablate.util.provenance import stable_hash, utc_now, versions


def sim_hash(sim: SimConfig) -> str:
    return stable_hash(asdict(sim), 10)


def gains_path(run: RunConfig) -> Path:
    """Gains file of the run's simulator (see ``PidConfig.gains_file``)."""
    if run.pid.gains_file != "auto":
        return Path(run.pid.gains_file)
    return Path(run.results_dir) / "pid" / f"{run.sim.name}-{sim_hash(run.sim)}.yaml"


def tune_and_write(run: RunConfig, show_progress: bool = True) -> tuple[PidGains, dict]:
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
            progress=lambda it, value: bar.update(1, sdf=f"{value:.4f}"),
        )
    meta = {
        "method": "gradient",
        "tuning_sdf_start": result.start_sdf,
        "tuning_sdf": result.tuned_sdf,
        "setting_seeds": list(run.eval.setting_seeds),
        "tune_episodes": run.pid.tune_episodes,
        "tune_iterations": run.pid.tune_iterations,
        "start_gains": asdict(start),
        "sim_hash": sim_hash(run.sim),
        "sim": asdict(run.sim),
        "versions": versions(),
        "created": utc_now(),
    }
    path = gains_path(run)
    write_gains(path, result.gains, meta)
    return result.gains, meta


def tuned_gains(run: RunConfig, show_progress: bool = True) -> PidGains:
    """The run's tuned PID gains: read from the gains file, tuned first if it is missing."""
    path = gains_path(run)
    if run.pid.gains_file != "auto" and not path.is_file():
        raise FileNotFoundError(f"PID gains file {path} does not exist: run the study that writes it (make tune) or use pid=gradient")
    if path.is_file():
        gains, meta = read_gains(path)
        if run.pid.gains_file == "auto" and meta.get("sim_hash") != sim_hash(run.sim):
            raise ValueError(f"PID gains file {path} was tuned for another simulator; delete it")
        return gains
    gains, _ = tune_and_write(run, show_progress)
    return gains
