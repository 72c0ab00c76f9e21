"""The report of ``mu2e-ablate validate``: the figure of the tracking comparison that
``studies.validate`` made (``<results_dir>/validation/tracking.png``/``.pdf``, the first
episode's unregulated spill, reduced against tracked) and its one-line summary."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.report.spills import plot_spills
from mu2e_ablate.task.closed_loop import SpillTrace


def report_validation(run: RunConfig, r: dict[str, Any], spills: dict[str, SpillTrace]) -> None:
    """Draw the comparison's figure and print its summary line (``r`` and ``spills``: what
    ``studies.validate.validate`` returned)."""
    out = Path(run.results_dir) / "validation"
    plot_spills(
        spills,
        run.sim.step_ms,
        run.sim.fill_bins,
        f"Unregulated spill, setting seed {r['setting_seed']}: reduced vs tracking",
        out / "tracking",
    )
    cl = r["closed_loop"]
    print(
        f"validation (setting {r['setting_seed']}, {r['episodes']} spills, {r['particles']:,} particles): "
        f"correlation {r['correlation']:.3f}, SDF reduced {r['sdf_reduced']:.3f} vs tracking {r['sdf_tracking']:.3f}; "
        f"fitted c {r['fitted']['triangle_factor']:.0f} (preset {r['preset']['triangle_factor']:.0f}), transit "
        f"{r['fitted']['transit_delay_ms']:.2f} + {r['fitted']['transit_tail_ms']:.2f} ms (preset "
        f"{r['preset']['transit_delay_ms']:.2f} + {r['preset']['transit_tail_ms']:.2f}), correlation with them "
        f"{r['correlation_fitted']:.3f}; tracked PID {cl['sdf_tracking_pid']:.3f} vs noise {cl['sdf_tracking_noise']:.3f}; "
        f"wrote {out}"
    )
