"""The cases a user's monitor data bring that a round trip does not (issue 38): spills of a
known preset made with the package's spill simulation, written as a user's monitor would
write them, read and fitted by ``calibrate`` (the command, at its defaults), and the fitted
preset against the true one by the round trip's tolerances (``tests/test_calibration.py``:
the median SDF within ``SDF_PULLS`` and each band share within ``SHARE_PULLS`` standard
errors of N spills' statistic, both presets simulated on 512 spills of other settings; every
line found at its harmonic and its amplitude within 15 %). Each case:

- ``mains+0.5%``, ``mains-0.5%``: the preset's lines at harmonics of 60.3 (59.7) Hz, the
  command at its default ``--mains-hz 60``;
- ``coarse 0.5 ms``, ``coarse 1 ms``: the 0.1 ms spills summed into samples of 0.5 (1) ms,
  as a counting monitor read out that often records them (time, counts);
- ``drift``: every spill's rate times 1 + s (t / T - 1/2) + q ((2 t / T - 1)^2 - 1/3), a slow
  trend of the extraction (s, q ~ N(0, DRIFT) per spill), which the preset does not have.

    .venv/bin/python tools/calibration_cases.py [--preset mu2e] [--spills 32] [CASE ...]

A case is either fitted within the tolerances, or refused by ``calibrate`` in one line (rc
2): anything else is a wrong answer given as a fit. docs/calibration.md quotes the output.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from mu2e_ablate.calibration.forward import unregulated_spills
from mu2e_ablate.calibration.spectrum import SpectrumAnalyser
from mu2e_ablate.calibration.spill_file import spill_text
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose

SDF_PULLS, SHARE_PULLS, LINE_TOLERANCE = 3.0, 4.0, 0.15
"""The round trip's tolerances (tests/test_calibration.py: SDF_PULLS, SHARE_PULLS, 15 %)."""
REFERENCE_SPILLS = 512
"""Spills of other settings on which the true and the fitted preset are compared."""
DRIFT = 0.6
"""rms of the drift case's slope and curvature per spill (relative rate over the spill)."""


def _mains(factor: float) -> Callable[[SimConfig], SimConfig]:
    return lambda cfg: replace(cfg, ripple_hz=[f * factor for f in cfg.ripple_hz])


def _same(cfg: SimConfig) -> SimConfig:
    return cfg


def _fine_files(rate: np.ndarray, directory: Path, step_ms: float) -> list[Path]:
    paths = []
    for i, r in enumerate(rate):
        paths.append(directory / f"spill_{i:03d}.txt")
        paths[-1].write_text(spill_text(r, step_ms, ["calibration case"]))
    return paths


def _coarse_files(sample_ms: float) -> Callable[[np.ndarray, Path, float], list[Path]]:
    """Files of a counting monitor read out every ``sample_ms``: the 0.1 ms rate summed."""

    def write(rate: np.ndarray, directory: Path, step_ms: float) -> list[Path]:
        k = int(round(sample_ms / step_ms))
        n = rate.shape[1] // k
        counts = rate[:, : n * k].reshape(rate.shape[0], n, k).sum(axis=2)
        paths = []
        for i, c in enumerate(counts):
            paths.append(directory / f"spill_{i:03d}.txt")
            lines = [f"{j * sample_ms:.6f},{v:.9g}" for j, v in enumerate(c)]
            paths[-1].write_text("# coarse monitor\ntime_ms,counts\n" + "\n".join(lines) + "\n")
        return paths

    return write


def _drift(rate: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    u = (np.arange(rate.shape[1]) + 0.5) / rate.shape[1]
    s = rng.normal(0.0, DRIFT, (rate.shape[0], 1))
    q = rng.normal(0.0, DRIFT, (rate.shape[0], 1))
    return rate * (1.0 + s * (u - 0.5) + q * ((2.0 * u - 1.0) ** 2 - 1.0 / 3.0))


Case = tuple[Callable[[SimConfig], SimConfig], Callable[..., list[Path]], bool, list[str]]
CASES: dict[str, Case] = {
    "nominal": (_same, _fine_files, False, []),
    "mains+0.5%": (_mains(1.005), _fine_files, False, []),
    "mains-0.5%": (_mains(0.995), _fine_files, False, []),
    "mains+0.5%, --mains-hz 60.3": (_mains(1.005), _fine_files, False, ["--mains-hz", "60.3"]),
    "coarse 0.5 ms": (_same, _coarse_files(0.5), False, []),
    "coarse 1 ms": (_same, _coarse_files(1.0), False, []),
    "drift": (_same, _fine_files, True, []),
}
"""Case -> (the true machine from the preset, how its spills are written, a drift added,
the command's options)."""


def _fit(
    files: list[Path], tmp: Path, options: list[str]
) -> tuple[int, str, SimConfig | None, float, str]:
    """``calibrate`` on ``files`` at its defaults: (rc, its last stderr line, the fitted
    preset or None, wall seconds, its stdout)."""
    from mu2e_ablate.cli import main

    os.environ["MU2E_CONF_DIR"] = str(tmp / "conf")
    out, err = io.StringIO(), io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(
            ["calibrate", *map(str, files), "--name", "case", *options, f"results_dir={tmp / 'r'}"]
        )
    wall = time.perf_counter() - start
    last = (err.getvalue().strip().splitlines() or [""])[-1]
    fitted = load_sim_config("case") if rc == 0 else None
    del os.environ["MU2E_CONF_DIR"]
    return rc, last, fitted, wall, out.getvalue()


def _compare(truth: SimConfig, fitted: SimConfig, n: int) -> tuple[bool, str]:
    """The round trip's verdict and a line of figures: fitted against true."""
    episodes = [Episode(5_000 + s, Purpose.EVAL, 0) for s in range(REFERENCE_SPILLS)]
    analyser = SpectrumAnalyser(truth.n_steps, truth.step_ms, truth.fill_bins, (60.0,))
    a = analyser.statistics(unregulated_spills(truth, episodes))
    b = analyser.statistics(unregulated_spills(replace(fitted, n_steps=truth.n_steps), episodes))
    sdf_error = math.sqrt(math.pi / 2.0) * float(a.sdf.std()) / math.sqrt(n)
    sdf_pull = float(np.median(b.sdf) - np.median(a.sdf)) / sdf_error
    share_pulls = (b.shares.mean(axis=0) - a.shares.mean(axis=0)) / (
        a.shares.std(axis=0) / math.sqrt(n)
    )

    def match(f: float, among: list[float]) -> float | None:  # the same harmonic, 0.2 %
        near = [g for g in among if abs(g / f - 1.0) < 2e-3]
        return near[0] if near else None

    found = dict(zip(fitted.ripple_hz, fitted.ripple_tune))
    true = dict(zip(truth.ripple_hz, truth.ripple_tune))
    matched = {f: match(f, list(found)) for f in true}
    ratios = [0.0 if g is None else found[g] / true[f] for f, g in matched.items()]
    extra = [f for f in found if match(f, list(true)) is None]
    lines_ok = not extra and all(abs(r - 1.0) <= LINE_TOLERANCE for r in ratios)
    ok = (
        abs(sdf_pull) <= SDF_PULLS and bool(np.all(np.abs(share_pulls) <= SHARE_PULLS)) and lines_ok
    )
    text = (
        f"SDF {np.median(b.sdf):.3f} vs {np.median(a.sdf):.3f} ({sdf_pull:+.1f} se, tol "
        f"{SDF_PULLS:g}); shares {'/'.join(f'{p:+.1f}' for p in share_pulls)} se (tol "
        f"{SHARE_PULLS:g}); lines {'/'.join(f'{r:.2f}' for r in ratios)} of true at "
        f"{'/'.join(f'{f:g}' for f in true)} Hz (fitted at "
        f"{'/'.join('-' if g is None else f'{g:g}' for g in matched.values())})"
        + (f", invented {'/'.join(f'{f:g}' for f in extra)} Hz" if extra else "")
        + f"; noise rms {fitted.noise_tune_rms / truth.noise_tune_rms:.2f}x, tau "
        f"{fitted.noise_tau_ms / truth.noise_tau_ms:.2f}x, monitor "
        f"{fitted.monitor_noise / truth.monitor_noise:.2f}x of true"
    )
    return ok, text


def run_case(name: str, preset: str, n: int) -> str:
    make_truth, write, drift, options = CASES[name]
    truth = make_truth(load_sim_config(preset))
    rate = unregulated_spills(truth, [Episode(s, Purpose.EVAL, 0) for s in range(n)])
    if drift:
        rate = _drift(rate, np.random.default_rng(38))
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        (tmp / "data").mkdir()
        (tmp / "conf").mkdir()
        files = write(rate, tmp / "data", truth.step_ms)
        rc, last, fitted, wall, out = _fit(files, tmp, options)
    if fitted is None:
        return f"{name}: refused (rc {rc}, {wall:.0f} s): {last}"
    ok, text = _compare(truth, fitted, n)
    said = [line for line in out.splitlines() if line.startswith(("case:", "mains", "drift"))]
    head = said[0].split(";")[0] if said else ""
    extra = "".join(f"\n    {line}" for line in said[1:] if line.startswith(("mains", "drift")))
    return (
        f"{name}: {'WITHIN' if ok else 'OUTSIDE'} the round trip's tolerances ({wall:.0f} s, "
        f"{head}): {text}{extra}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="mu2e")
    parser.add_argument("--spills", type=int, default=32)
    parser.add_argument("cases", nargs="*", default=list(CASES))
    args = parser.parse_args()
    torch.set_num_threads(1)
    for name in args.cases:
        print(run_case(name, args.preset, args.spills), flush=True)


if __name__ == "__main__":
    sys.exit(main())
