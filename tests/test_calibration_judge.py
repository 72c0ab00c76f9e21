"""The judgement of a calibration (issue 38, ``calibration.judge``): the fitted machine judged
against its own null distribution. A round trip's own fit passes; each wrong model (the mains
off nominal, a slow drift, a monitor sampled coarser than the bin) fails, naming the
statistic it moves; ``calibrate`` refuses a poor fit with rc 2 and writes nothing, and writes
it with ``--accept-poor-fit``, the p-value in the preset's header and the table.

Cheap: 8 to 16 spills, 199 replicates where the test names the count (the smallest p-value,
0.005, is below the threshold 0.01), the fit at a small budget. The threshold's own figures
(20 round trips, the wrong models at 32 spills): tools/judge_threshold.py."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from mu2e_ablate.calibration.forward import unregulated_spills
from mu2e_ablate.calibration.judge import THRESHOLD, judge
from mu2e_ablate.calibration.spill_file import spill_text
from mu2e_ablate.cli import EXIT_BAD_INPUT, main
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose

N_SPILLS = 16
"""Spills of the wrong-model tests (settings 20,000 ..)."""
COMMON = "lines' common frequency offset [%]"
FIT = ["--max-harmonic", "12", "--sim-spills", "64"]
"""The command's fit budget in these tests."""


@pytest.fixture(scope="module")
def mu2e():
    torch.set_num_threads(1)
    truth = load_sim_config("mu2e")
    episodes = [Episode(20_000 + i, Purpose.EVAL, 0) for i in range(N_SPILLS)]
    return truth, episodes, unregulated_spills(truth, episodes)


def _ramp(truth, half_range: float) -> np.ndarray:
    """A linear drift of the rate from -half_range to +half_range over the spill."""
    t_ms = (np.arange(truth.n_steps) + 0.5) * truth.step_ms
    return half_range * (2.0 * t_ms / t_ms[-1] - 1.0)


def _judged(data, truth):
    return judge(data, truth, fit_spreads=True, replicates=199)


def test_the_right_machine_passes(mu2e):
    truth, _, rate = mu2e
    verdict = _judged(rate, truth)
    print(verdict.line())
    assert verdict.passed and verdict.p_value > 0.05
    assert verdict.replicates == 199 and len(verdict.refitted) == 10


def test_lines_off_their_nominal_frequency_fail_on_their_offset(mu2e):
    """(a) The mains 0.5 % above nominal: the preset at 60 Hz fails, the statistic farthest
    off the lines' common frequency offset (or the 720 Hz line's own: the highest line
    drifts most in phase over the spill)."""
    truth, episodes, _ = mu2e
    off = replace(truth, ripple_hz=[f * 1.005 for f in truth.ripple_hz])
    verdict = _judged(unregulated_spills(off, episodes), truth)
    print(verdict.line())
    assert verdict.p_value < THRESHOLD and not verdict.passed
    assert verdict.worst(1)[0].name in (COMMON, "line frequency offset 720 Hz")
    common = next(p for p in verdict.pulls if p.name == COMMON)
    assert common.measured - common.expected > 0.2 and common.pull > 3.0  # [%] of 0.5


def test_a_slow_drift_fails_on_the_envelope(mu2e):
    """(b) A linear drift of +-15 % of the rate over the spill: the envelope's slope."""
    truth, _, rate = mu2e
    verdict = _judged(rate + _ramp(truth, 0.15), truth)
    print(verdict.line())
    assert verdict.p_value < THRESHOLD and not verdict.passed
    assert verdict.worst(1)[0].name == "envelope slope"


def test_a_coarse_monitor_fails_on_the_noise_floor(mu2e):
    """(c) 1 ms samples (the mean rate over each) interpolated at the 0.1 ms bin centres,
    judged against the model of 0.1 ms bins: the floor above the samples' Nyquist frequency
    is gone."""
    truth, _, rate = mu2e
    samples = rate.reshape(N_SPILLS, -1, 10).mean(axis=2)
    centres = (np.arange(truth.n_steps) + 0.5) * truth.step_ms
    middles = np.arange(samples.shape[1]) + 0.5
    coarse = np.stack([np.interp(centres, middles, s) for s in samples])
    verdict = _judged(coarse, truth)
    print(verdict.line())
    assert verdict.p_value < THRESHOLD and not verdict.passed
    worst = verdict.worst(1)[0]
    assert worst.name.startswith("log noise floor") and worst.measured < worst.expected


# --------------------------------------------------------------------------- the command


def _files(directory: Path, rate: np.ndarray) -> list[str]:
    directory.mkdir()
    paths = []
    for i, r in enumerate(rate):
        paths.append(directory / f"s_{i:03d}.txt")
        paths[-1].write_text(spill_text(r, 0.1, ["a test spill"]))
    return [str(p) for p in paths]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _judgement_row(table: Path) -> dict[str, str]:
    with table.open(newline="") as handle:
        return next(r for r in csv.DictReader(handle) if r["key"] == "judgement p-value")


@pytest.fixture
def workdir(tmp_path, monkeypatch) -> Path:
    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MU2E_CONF_DIR", raising=False)
    return tmp_path


def test_calibrate_writes_a_good_fit_with_its_p_value(workdir, mu2e, capsys):
    truth, _, rate = mu2e
    files = _files(workdir / "spills", rate[:8])
    args = ["calibrate", *files, "--name", "good", *FIT, f"results_dir={workdir / 'results'}"]
    assert main(args) == 0
    first = (workdir / "conf" / "sim" / "good.yaml").read_text().splitlines()[:2]
    assert "(converged, p = " in first[0] and "POOR" not in first[0], first
    assert first[1].startswith("# judgement: p = ") and "(good;" in first[1]
    assert "converged, p = " in capsys.readouterr().out
    row = _judgement_row(workdir / "results" / "tables" / "calibration" / "good.csv")
    assert row["status"] == "good" and float(row["value"]) >= THRESHOLD


def test_calibrate_refuses_a_poor_fit_and_writes_it_when_asked(workdir, mu2e, capsys):
    """Spills with a drift of +-15 % over the spill, which no key of the model makes: rc 2,
    one line with the p-value, the threshold, the worst statistic and the way out, nothing
    written (conf/, figures/, tables/); with ``--accept-poor-fit`` written, said so."""
    truth, _, rate = mu2e
    files = _files(workdir / "spills", rate[:8] + _ramp(truth, 0.15))
    results = f"results_dir={workdir / 'results'}"
    before = _tree(workdir)
    capsys.readouterr()
    assert main(["calibrate", *files, "--name", "poor", *FIT, results]) == EXIT_BAD_INPUT
    errors = [
        line
        for line in capsys.readouterr().err.splitlines()
        if line.startswith("mu2e-ablate: error:")
    ]
    assert len(errors) == 1, errors
    for needle in ("is poor: p = ", f"below the threshold {THRESHOLD:g}", "envelope slope"):
        assert needle in errors[0], (needle, errors[0])
    assert "nothing written" in errors[0] and "--accept-poor-fit" in errors[0]
    assert _tree(workdir) == before
    assert main(["calibrate", *files, "--name", "poor", *FIT, results, "--accept-poor-fit"]) == 0
    first = (workdir / "conf" / "sim" / "poor.yaml").read_text().splitlines()[0]
    assert "POOR FIT written with --accept-poor-fit: p = " in first, first
    assert "POOR FIT, accepted" in capsys.readouterr().out
    row = _judgement_row(workdir / "results" / "tables" / "calibration" / "poor.csv")
    assert row["status"] == "poor (accepted)" and float(row["value"]) < THRESHOLD
    assert "envelope slope" in row["note"]
