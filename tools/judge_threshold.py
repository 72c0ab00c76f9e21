"""The threshold of calibrate's judgement (``calibration.judge``), measured.

For each preset, ``--samples`` round trips at fresh seeds: ``--spills`` unregulated spills of
the preset (held-out spill 0 of setting seeds 10,000 + 1,000 k + i, as ``spills`` simulates
them), fitted by calibrate's fit from the default base preset (``sim=mu2e``) at the default
budget, and judged as calibrate judges (``--replicates``: by default ``judge.replicates_for``, 999
for 32 spills, so the p-value resolves 0.001); then how
many of them pass at each candidate threshold. Then the wrong models, each judged against the
preset itself (the right machine but for the one thing the data have and the model has not,
so the verdict does not depend on the fit): (a) the lines at 0.5 % above their nominal
frequency (the mains off nominal), (b) a slow drift of the rate, a linear ramp of +-10 % of
the mean over the spill (and of +-5 %, to show where the judgement stops seeing it), (c)
the monitor sampled every 1 ms (the mean rate over each ms) and interpolated at the 0.1 ms
bin centres, as calibrate reads such a file; and how many of them fail. docs/calibration.md
holds its output.

    .venv/bin/python tools/judge_threshold.py                      # mu2e and pathological
    .venv/bin/python tools/judge_threshold.py mu2e --samples 20 --replicates 999
    .venv/bin/python tools/judge_threshold.py mu2e --mains-search 0   # the fit at 60 Hz
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

from mu2e_ablate.calibration.fit import FitOptions, calibrate
from mu2e_ablate.calibration.forward import unregulated_spills
from mu2e_ablate.calibration.judge import judge, judge_fit, replicates_for
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose

THRESHOLDS = (0.01, 0.005, 0.001)


def sample(truth: SimConfig, k: int, n: int) -> list[Episode]:
    """Round trip k's spills: settings no test, study or other round trip uses."""
    return [Episode(10_000 + 1_000 * k + i, Purpose.EVAL, 0) for i in range(n)]


def mains_off(truth: SimConfig, episodes: list[Episode], relative: float = 0.005) -> np.ndarray:
    """(a): the preset's spills with every line ``relative`` above its frequency."""
    off = replace(truth, ripple_hz=[f * (1.0 + relative) for f in truth.ripple_hz])
    return unregulated_spills(off, episodes)


def drifted(truth: SimConfig, rate: np.ndarray, half_range: float) -> np.ndarray:
    """(b): a linear ramp from -half_range to +half_range [nominal rate] added to the rate."""
    t_ms = (np.arange(truth.n_steps) + 0.5) * truth.step_ms
    return rate + half_range * (2.0 * t_ms / t_ms[-1] - 1.0)[None, :]


def coarse(truth: SimConfig, rate: np.ndarray, sample_ms: float = 1.0) -> np.ndarray:
    """(c): the mean rate over each ``sample_ms``, interpolated at the bin centres from the
    samples' middles (``spill_file.read_spill`` on such a file of counts)."""
    k = int(round(sample_ms / truth.step_ms))
    n = rate.shape[1] // k * k
    samples = rate[:, :n].reshape(rate.shape[0], -1, k).mean(axis=2)
    middles = (np.arange(samples.shape[1]) + 0.5) * sample_ms
    centres = (np.arange(truth.n_steps) + 0.5) * truth.step_ms
    return np.stack([np.interp(centres, middles, s) for s in samples])


def counts(p_values: list[float]) -> str:
    return ", ".join(
        f"p >= {t:g}: {sum(p >= t for p in p_values)} of {len(p_values)}" for t in THRESHOLDS
    )


def run(
    preset: str, samples: int, spills: int, replicates: int | None, options: FitOptions
) -> None:
    truth = load_sim_config(preset)
    base = load_sim_config("mu2e")
    round_trip: list[float] = []
    wrong: dict[str, list[float]] = {
        "(a) mains +0.5 %": [],
        "(b) drift +-10 %": [],
        "(b) drift +-5 %": [],
        "(c) 1 ms samples": [],
    }
    for k in range(samples):
        episodes = sample(truth, k, spills)
        rate = unregulated_spills(truth, episodes)
        started = time.perf_counter()
        fit = calibrate(rate, base, options, log=lambda line: None)
        fitted = time.perf_counter() - started
        verdict = judge_fit(fit, replicates=replicates)
        round_trip.append(verdict.p_value)
        print(
            f"{preset} round trip {k:2d}: fit {fitted:.0f} s "
            f"({'converged' if fit.converged else 'NOT converged'}, "
            f"lines {', '.join(f'{f:g}' for f in fit.sim.ripple_hz)} Hz), judgement "
            f"{verdict.seconds:.1f} s: p = {verdict.p_value:.4f}, chi2 {verdict.statistic:.1f} "
            f"(null median {np.median(verdict.null):.1f}); worst: {verdict.worst_text(2)}",
            flush=True,
        )
        cases = {
            "(a) mains +0.5 %": mains_off(truth, episodes),
            "(b) drift +-10 %": drifted(truth, rate, 0.10),
            "(b) drift +-5 %": drifted(truth, rate, 0.05),
            "(c) 1 ms samples": coarse(truth, rate),
        }
        for name, data in cases.items():
            result = judge(data, truth, fit_spreads=spills >= 8, replicates=replicates)
            wrong[name].append(result.p_value)
            print(
                f"{preset}   {name} against {preset}: p = {result.p_value:.4f}, chi2 "
                f"{result.statistic:.1f}; worst: {result.worst_text(1)}",
                flush=True,
            )
    shown = replicates or replicates_for(spills)
    print(f"{preset}: round trips passing ({shown} replicates): {counts(round_trip)}")
    for name, p_values in wrong.items():
        failing = ", ".join(
            f"p < {t:g}: {sum(p < t for p in p_values)} of {len(p_values)}" for t in THRESHOLDS
        )
        print(f"{preset}: {name} failing: {failing}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("presets", nargs="*", default=["mu2e", "pathological"])
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--spills", type=int, default=32)
    parser.add_argument("--replicates", type=int, default=None)
    parser.add_argument(
        "--mains-search",
        type=float,
        default=None,
        help="the fit's relative mains search (0: the lines at the nominal harmonics)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    options = FitOptions()
    if args.mains_search is not None:
        options = replace(options, mains_search=args.mains_search)
    for preset in args.presets:
        run(preset, args.samples, args.spills, args.replicates, options)


if __name__ == "__main__":
    main()
