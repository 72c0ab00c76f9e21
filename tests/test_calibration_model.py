"""Issue 38: the fit compares like with like. The mains frequency is found from the spills
(off-nominal lines are fitted where they are); a monitor sampled coarser than the control
bin has its sampling applied to the simulated spills (the same map ``read_spill`` applies to
the file); a slow drift is removed from the measured and simulated spills alike and said.
Each case is fitted within the round trip's tolerances (``test_calibration``'s) or refused
in one line. ``tools/calibration_cases.py`` runs every case at the command's defaults."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_calibration import SDF_PULLS, SHARE_PULLS

from mu2e_ablate.calibration.fit import FitOptions, calibrate
from mu2e_ablate.calibration.forward import unregulated_spills
from mu2e_ablate.calibration.spectrum import MAINS_SEARCH, SpectrumAnalyser
from mu2e_ablate.calibration.spill_file import Sampling, SpillFormat, read_spill, read_spills
from mu2e_ablate.cli import EXIT_BAD_INPUT, main
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.errors import SpillFileError
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose

N_SPILLS = 32
BUDGET = FitOptions(max_harmonic=12, sim_spills=128, detection_spills=64)
"""A cheap fit: the harmonics to 720 Hz (the presets' highest line), half the batch."""


def _spills(cfg: SimConfig, n: int = N_SPILLS) -> np.ndarray:
    return unregulated_spills(cfg, [Episode(s, Purpose.EVAL, 0) for s in range(n)])


def _coarse_file(path: Path, rate: np.ndarray, sample_ms: float, step_ms: float = 0.1) -> Path:
    """``rate`` per bin of ``step_ms`` summed into samples of ``sample_ms`` (time, counts)."""
    k = int(round(sample_ms / step_ms))
    counts = rate[: rate.size // k * k].reshape(-1, k).sum(axis=1)
    lines = [f"{j * sample_ms:.6f},{c:.12g}" for j, c in enumerate(counts)]
    path.write_text("time_ms,counts\n" + "\n".join(lines) + "\n")
    return path


def _within_round_trip(truth: SimConfig, fitted: SimConfig, n: int = N_SPILLS) -> None:
    """The round trip's verdict (test_calibration): median SDF within ``SDF_PULLS`` and the
    band shares within ``SHARE_PULLS`` standard errors of n spills, both presets simulated
    on the same 256 spills of other settings; every line found where it is, within 15 %."""
    assert len(fitted.ripple_hz) == len(truth.ripple_hz), fitted.ripple_hz
    assert np.allclose(fitted.ripple_hz, truth.ripple_hz, rtol=2e-3), fitted.ripple_hz
    ratio = np.asarray(fitted.ripple_tune) / np.asarray(truth.ripple_tune)
    assert np.all(np.abs(ratio - 1.0) <= 0.15), ratio
    episodes = [Episode(5_000 + s, Purpose.EVAL, 0) for s in range(256)]
    analyser = SpectrumAnalyser(truth.n_steps, truth.step_ms, truth.fill_bins, (60.0,))
    a = analyser.statistics(unregulated_spills(truth, episodes))
    b = analyser.statistics(unregulated_spills(fitted, episodes))
    sdf_error = math.sqrt(math.pi / 2.0) * float(a.sdf.std()) / math.sqrt(n)
    assert abs(float(np.median(b.sdf) - np.median(a.sdf))) <= SDF_PULLS * sdf_error
    share_error = a.shares.std(axis=0) / math.sqrt(n)
    gaps = (b.shares.mean(axis=0) - a.shares.mean(axis=0)) / share_error
    assert np.all(np.abs(gaps) <= SHARE_PULLS), gaps


# ------------------------------------------------------------------ the monitor's sampling


@pytest.mark.parametrize(
    ("sample_ms", "quantity"), [(0.5, "counts"), (1.0, "rate"), (0.3, "counts")]
)
def test_the_sampling_map_is_what_read_spill_makes_of_a_file(tmp_path, sample_ms, quantity):
    """A fine rate recorded by a coarse monitor and read back (``read_spill``) is the fine
    rate through ``Sampling.matrix``: the map the fit applies to its simulated spills."""
    rng = np.random.default_rng(1)
    fine = 1.0 + 0.3 * np.sin(np.arange(430) / 3.0) + 0.05 * rng.standard_normal(430)
    k = sample_ms / 0.1
    if quantity == "counts" and abs(k - round(k)) < 1e-9:
        path = _coarse_file(tmp_path / "c.txt", fine, sample_ms)
    else:  # the mean rate over each sample's interval, from the rate's cumulative sum
        edges = np.arange(0.0, 43.0 + 1e-9, sample_ms)
        cumulative = np.interp(
            edges, np.arange(431) * 0.1, np.concatenate([[0], np.cumsum(fine)]) * 0.1
        )
        means = np.diff(cumulative) / sample_ms
        path = tmp_path / "c.txt"
        path.write_text("".join(f"{t:.6f} {v:.12g}\n" for t, v in zip(edges, means)))
    spill = read_spill(path, SpillFormat(quantity=quantity), 0.1)
    assert spill.sampling == Sampling(pytest.approx(sample_ms), quantity)
    n = spill.rate.size
    mapped = spill.sampling.matrix(n, 0.1) @ fine[:n]
    scale = spill.rate.mean() / mapped.mean()
    assert np.allclose(spill.rate, mapped * scale, rtol=1e-6, atol=1e-6 * spill.rate.mean())


def test_sampling_the_fit_cannot_use_is_one_line(tmp_path):
    t = np.arange(0.0, 43.0, 0.5)
    jitter = t + np.random.default_rng(0).uniform(0.0, 0.1, t.size)
    irregular = tmp_path / "irregular.txt"
    irregular.write_text("".join(f"{a:.6f} 5\n" for a in jitter))
    with pytest.raises(
        SpillFileError, match=r"irregular.txt: sampled at intervals of .* accepted a regular"
    ):
        read_spill(irregular, SpillFormat(), 0.1)
    coarse = tmp_path / "coarse.txt"
    coarse.write_text("".join(f"{a:.6f} 5\n" for a in np.arange(0.0, 43.0, 2.5)))
    with pytest.raises(SpillFileError, match=r"coarse.txt: sampled every 2.5 ms.*at most 2 ms"):
        read_spill(coarse, SpillFormat(), 0.1)
    uneven = tmp_path / "uneven.txt"
    uneven.write_text("".join(f"{a:.6f} 5\n" for a in np.arange(0.0, 43.0, 0.07)))
    with pytest.raises(
        SpillFileError, match=r"uneven.txt: sampled every 0.07 ms, which puts 1 to 2"
    ):
        read_spill(uneven, SpillFormat(), 0.1)
    rate = np.ones(430)
    one = _coarse_file(tmp_path / "half.txt", rate, 0.5)
    other = _coarse_file(tmp_path / "whole.txt", rate, 1.0)
    with pytest.raises(
        SpillFileError,
        match=r"whole.txt: sampled every 1 ms where .*half.txt is sampled every 0.5 ms: accepted spill files of one sampling",
    ):
        read_spills([one, other], SpillFormat(), 0.1)


def test_coarse_sampling_is_fitted_as_the_monitor_sampled_it(tmp_path):
    """32 spills of the pathological preset as a counting monitor read out every 0.5 ms
    records them: fitted within the round trip's tolerances (the simulated spills sampled
    alike; compared at 0.1 ms as they are, the fit put the >1 kHz share 12 standard errors
    off and found the 720 Hz line at half its amplitude)."""
    torch.set_num_threads(1)
    truth = load_sim_config("pathological")
    files = [_coarse_file(tmp_path / f"s{i:02d}.txt", r, 0.5) for i, r in enumerate(_spills(truth))]
    spills = read_spills(files, SpillFormat(), 0.1)
    assert spills[0].sampling == Sampling(0.5, "counts")
    rates = np.stack([s.rate for s in spills])
    base = replace(load_sim_config("mu2e"), n_steps=rates.shape[1])
    fit = calibrate(rates, base, BUDGET, log=lambda line: None, sampling=spills[0].sampling)
    assert fit.sampling == spills[0].sampling
    _within_round_trip(truth, replace(fit.sim, n_steps=truth.n_steps))


def test_a_sampling_whose_nyquist_hides_candidate_lines_is_refused(tmp_path, monkeypatch, capsys):
    """Sampled every 1 ms (Nyquist 500 Hz), the default candidates (to 960 Hz) cannot be
    seen: one line naming the file, its sampling and what is accepted, rc 2, nothing
    written (fitted, the 720 Hz line was lost)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MU2E_CONF_DIR", raising=False)
    files = [
        _coarse_file(tmp_path / f"s{i}.txt", r, 1.0)
        for i, r in enumerate(_spills(load_sim_config("mu2e"), 2))
    ]
    before = sorted(tmp_path.rglob("*"))
    assert main(["calibrate", *map(str, files), f"results_dir={tmp_path / 'r'}"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mu2e-ablate: error:"), err
    for needle in (
        "s0.txt",
        "sampled every 1 ms",
        "Nyquist frequency 500 Hz",
        "--max-harmonic up to 8",
    ):
        assert needle in err[0], (needle, err[0])
    assert sorted(tmp_path.rglob("*")) == before


# ------------------------------------------------------------------------- the mains


def test_off_nominal_mains_is_found_and_fitted_there():
    """The pathological preset's lines at harmonics of 60.3 Hz (0.5 % off), the fit at its
    default 60 Hz: the mains found within 0.1 Hz (its uncertainty stated), and the preset
    fitted at its harmonics within the round trip's tolerances."""
    torch.set_num_threads(1)
    pathological = load_sim_config("pathological")
    truth = replace(pathological, ripple_hz=[f * 1.005 for f in pathological.ripple_hz])
    searched = replace(BUDGET, mains_search=MAINS_SEARCH)  # opt-in (FitOptions.mains_search)
    fit = calibrate(_spills(truth), load_sim_config("mu2e"), searched, log=lambda line: None)
    assert fit.mains is not None
    assert abs(fit.mains.used_hz - 60.3) < 0.1, fit.mains.describe()
    assert 0.0 < fit.mains.uncertainty_hz < 0.1
    _within_round_trip(truth, fit.sim)


# ------------------------------------------------------------------------- a drift


def test_a_trend_moves_none_of_the_fits_statistics_and_is_said():
    """An additive quadratic trend on every spill leaves the fit's statistics (``detrend``)
    as they were, while the drift check sees its power below the lowest line."""
    cfg = load_sim_config("mu2e")
    rate = _spills(cfg, 16)
    m = cfg.n_steps
    u = 2.0 * (np.arange(m - cfg.fill_bins) + 0.5) / (m - cfg.fill_bins) - 1.0
    trend = np.zeros((16, m))
    trend[:, cfg.fill_bins :] = np.outer(np.linspace(-0.6, 0.6, 16), u) + 0.4 * (
        u**2 - np.mean(u**2)
    )
    analyser = SpectrumAnalyser(m, cfg.step_ms, cfg.fill_bins, (60.0, 120.0), detrend=True)
    plain, drifted = analyser.statistics(rate), analyser.statistics(rate + trend)
    for key in ("sdf", "shares", "line_power", "floor_power"):
        assert np.allclose(getattr(plain, key), getattr(drifted, key), rtol=1e-6, atol=1e-12), key
    assert drifted.slow_power.mean() > 3.0 * plain.slow_power.mean()


def test_a_slow_drift_is_not_taken_for_monitor_noise_and_is_reported():
    """32 spills of the mu2e preset, each times a random slow trend (slope and curvature of
    rms 0.6 over the spill): fitted within the round trip's tolerances, the monitor noise
    within 30 % of the preset's, and the drift said as a misfit of the power below 60 Hz."""
    torch.set_num_threads(1)
    truth = load_sim_config("mu2e")
    rate = _spills(truth)
    rng = np.random.default_rng(38)
    u = (np.arange(rate.shape[1]) + 0.5) / rate.shape[1]
    s, q = rng.normal(0.0, 0.6, (2, rate.shape[0], 1))
    rate = rate * (1.0 + s * (u - 0.5) + q * ((2.0 * u - 1.0) ** 2 - 1.0 / 3.0))
    fit = calibrate(rate, truth, BUDGET, log=lambda line: None)
    assert fit.drift is not None and fit.drift.misfit, fit.drift
    assert "drift: the power below 60 Hz is" in fit.drift.describe()
    assert abs(fit.sim.monitor_noise / truth.monitor_noise - 1.0) < 0.3
    _within_round_trip(truth, fit.sim)
