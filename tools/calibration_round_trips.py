"""Round trips of the calibration on disjoint samples: for each preset, 8 samples of 32
unregulated spills (setting seeds 0-31, 100-131, ..., 700-731, held-out spill 0 of each),
each calibrated back at the default budget; per sample, the fitted preset's median SDF and
band shares against the preset's on 1024 spills of other settings (the fit's gap), the same
of the sample itself (the sample's gap), and the largest line error. docs/calibration.md
holds its output.

    .venv/bin/python tools/calibration_round_trips.py mu2e pathological
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from mu2e_ablate.calibration.fit import FitOptions, calibrate
from mu2e_ablate.calibration.forward import unregulated_spills
from mu2e_ablate.calibration.spectrum import SpectrumAnalyser
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose


def round_trips(preset: str) -> None:
    truth = load_sim_config(preset)
    analyser = SpectrumAnalyser(truth.n_steps, truth.step_ms, truth.fill_bins, (60.0,))
    reference = [Episode(5000 + i, Purpose.EVAL, 0) for i in range(1024)]
    expected = analyser.statistics(unregulated_spills(truth, reference))
    for first in range(0, 800, 100):
        sample = unregulated_spills(truth, [Episode(first + s, Purpose.EVAL, 0) for s in range(32)])
        start = time.perf_counter()
        fit = calibrate(sample, load_sim_config("mu2e"), FitOptions(), log=lambda line: None)
        seconds = time.perf_counter() - start
        if fit.sim.ripple_hz != truth.ripple_hz:
            print(f"{preset} {first}-{first + 31}: lines {fit.sim.ripple_hz}", flush=True)
            continue
        fitted = analyser.statistics(unregulated_spills(fit.sim, reference))
        measured = analyser.statistics(sample)
        lines = np.asarray(fit.sim.ripple_tune) / np.asarray(truth.ripple_tune) - 1.0
        median = float(np.median(expected.sdf))
        print(
            f"{preset} {first}-{first + 31}: {seconds:.0f} s, fit SDF gap "
            f"{np.median(fitted.sdf) - median:+.4f}, sample SDF gap "
            f"{np.median(measured.sdf) - median:+.4f}, fit share gap "
            f"{np.abs(fitted.shares.mean(0) - expected.shares.mean(0)).max():.3f}, sample share gap "
            f"{np.abs(measured.shares.mean(0) - expected.shares.mean(0)).max():.3f}, lines "
            f"{np.round(lines, 3)}",
            flush=True,
        )


if __name__ == "__main__":
    torch.set_num_threads(1)
    for name in sys.argv[1:] or ["mu2e", "pathological"]:
        round_trips(name)
