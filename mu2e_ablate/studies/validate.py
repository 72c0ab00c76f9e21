"""Validate the reduced model against macro-particle tracking (``mu2e-ablate validate``;
its figure and summary line are ``report.validation``'s, composed by the command line).

For ``validate.episodes`` spills of setting ``validate.setting_seed`` at the default
ripple, both backends get the same disturbance. Written to
``<results_dir>/validation/tracking.json``:

- ``correlation``: Pearson correlation of the 0.1 ms bins (after fill-up) of the reduced
  and the tracked unregulated spill, mean over the spills;
- ``sdf_reduced``, ``sdf_tracking``: their mean SDFs;
- ``fitted``: the reduced model's constants measured from tracking (triangle factor from
  the static extracted fraction, transit kernel from the response to a tune step), and
  ``correlation_fitted``: the correlation with those constants put into the reduced model;
- ``closed_loop``: SDF of the tracked spills unregulated and under the tuned PID.

``validate`` returns that record and the first episode's spills, reduced and tracked, which
``report.validation`` overlays in ``tracking.png``/``.pdf``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import SpillTrace, unregulated
from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.provenance import utc_now, versions


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


def validate(run: RunConfig) -> tuple[dict[str, Any], dict[str, SpillTrace]]:
    """Run the comparison, write ``<results_dir>/validation/tracking.json``; return its record
    and the first episode's spills by label (``reduced model``, ``tracking (N particles)``)."""
    from mu2e_ablate.controllers.gains import tuned_gains
    from mu2e_ablate.controllers.pid import PidController
    from mu2e_ablate.sim.tracking import fit_transit, fit_triangle_factor
    from mu2e_ablate.task.evaluate import simulate

    v = run.validate
    reduced = replace(run.sim, backend="reduced")
    tracking = replace(run.sim, backend="tracking", tracking_particles=v.particles)
    episodes = [Episode(v.setting_seed, Purpose.FIGURE, i) for i in range(v.episodes)]
    fill = run.sim.fill_bins
    start = time.perf_counter()
    tracked = simulate(tracking, episodes, unregulated)
    tracking_s = (time.perf_counter() - start) / len(episodes)
    modelled = simulate(reduced, episodes, unregulated)
    fitted = {**fit_triangle_factor(run.sim), **fit_transit(run.sim)}
    fit: dict[str, Any] = fitted
    refit = replace(
        reduced,
        triangle_factor=float(fit["triangle_factor"]),
        transit_delay_ms=float(fit["transit_delay_ms"]),
        transit_tail_ms=float(fit["transit_tail_ms"]),
    )
    modelled_fit = simulate(refit, episodes, unregulated)
    a = modelled.delivered[:, fill:].double().numpy()
    b = tracked.delivered[:, fill:].double().numpy()
    c = modelled_fit.delivered[:, fill:].double().numpy()
    gains = tuned_gains(run)
    pid_tracked = simulate(tracking, episodes, PidController(gains))
    result = {
        "correlation": float(np.mean([_pearson(a[i], b[i]) for i in range(len(episodes))])),
        "correlation_per_spill": [_pearson(a[i], b[i]) for i in range(len(episodes))],
        "sdf_reduced": float(modelled.sdf(fill).mean()),
        "sdf_tracking": float(tracked.sdf(fill).mean()),
        "correlation_fitted": float(np.mean([_pearson(c[i], b[i]) for i in range(len(episodes))])),
        "sdf_reduced_fitted": float(modelled_fit.sdf(fill).mean()),
        "fitted": fitted,
        "preset": {
            k: getattr(run.sim, k)
            for k in ("triangle_factor", "transit_delay_ms", "transit_tail_ms")
        },
        "closed_loop": {
            "sdf_tracking_noise": float(tracked.sdf(fill).mean()),
            "sdf_tracking_pid": float(pid_tracked.sdf(fill).mean()),
            "pid_gains": asdict(gains),
        },
        "setting_seed": v.setting_seed,
        "episodes": v.episodes,
        "particles": v.particles,
        "tracking_seconds_per_spill": tracking_s,
        "sim": asdict(run.sim),
        "versions": versions(),
        "created": utc_now(),
    }
    out = Path(run.results_dir) / "validation"
    write_text_atomic(out / "tracking.json", json.dumps(result, indent=2) + "\n")

    def first_spill(trace: SpillTrace) -> SpillTrace:
        return SpillTrace(trace.delivered[:1], trace.observed[:1], trace.command[:1])

    spills = {
        "reduced model": first_spill(modelled),
        f"tracking ({v.particles:,} particles)": first_spill(tracked),
    }
    return result, spills
