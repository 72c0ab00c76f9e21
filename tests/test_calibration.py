"""Calibration (issue 28): the vectorised unregulated spill is the reduced model's; spill
files are read as documented; spills simulated from a preset and calibrated back give the
preset again; every bad input is one line, exit 2, nothing written.

The round trip runs at the default budget but with the candidate harmonics cut at 720 Hz
(the presets' highest line), so the file stays well under a minute; its tolerances are
standard errors of the measured spills' statistics (``SDF_PULLS``); ``make bench`` times the
whole default."""

from __future__ import annotations

import math
import shlex
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from mu2e_ablate.calibration.forward import unregulated_spills
from mu2e_ablate.calibration.preset_writer import resonator_override
from mu2e_ablate.calibration.spectrum import SpectrumAnalyser
from mu2e_ablate.calibration.spill_file import SpillFormat, read_spill, spill_text
from mu2e_ablate.cli import EXIT_BAD_INPUT, main
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.presets import load_sim_config
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import run_closed_loop, unregulated
from mu2e_ablate.task.metrics import band_variance_shares

SHRUNK = ["--max-harmonic", "12", "--judge-replicates", "199"]
"""The test's fit budget (see the module docstring), and the judgement's null at its fewest
samples (a fit is refused when none of 199 reaches its T): a fifth of the default's cost."""


@pytest.mark.parametrize("preset", ["mu2e", "pathological"])
def test_the_vectorised_unregulated_spill_is_the_reduced_models(preset):
    cfg = load_sim_config(preset, dtype="float64")
    episodes = [Episode(s, Purpose.EVAL, s % 2) for s in range(5)]
    trace = run_closed_loop(ReducedSpillModel(cfg), draw_disturbance(cfg, episodes), unregulated)
    fast = unregulated_spills(cfg, episodes)
    assert np.abs(fast - trace.observed.numpy()).max() < 1e-10
    assert np.abs(fast - trace.observed.numpy()).max() < 1e-3 * np.abs(fast).max()


def test_the_analysers_band_shares_are_the_metrics():
    rate = unregulated_spills(
        load_sim_config("mu2e"), [Episode(s, Purpose.EVAL, 0) for s in range(4)]
    )
    stats = SpectrumAnalyser(430, 0.1, 5, (60.0, 120.0)).statistics(rate)
    assert np.allclose(stats.shares, band_variance_shares(rate[:, 5:], 0.1), atol=1e-12)
    x = rate[:, 5:] / rate[:, 5:].mean(axis=1, keepdims=True)
    assert np.allclose(stats.sdf, 1.0 / (1.0 + x.var(axis=1)))


def test_a_line_of_known_amplitude_is_measured_as_it_is():
    t_ms = (np.arange(430) + 0.5) * 0.1
    rate = (
        1.0 + 0.3 * np.sin(2 * np.pi * 0.18 * t_ms + 0.4) + 0.05 * np.cos(2 * np.pi * 0.36 * t_ms)
    )
    stats = SpectrumAnalyser(430, 0.1, 0, (60.0, 120.0, 180.0, 360.0)).statistics(rate[None])
    expected = np.array([0.0, 0.0, 0.3, 0.05]) / rate.mean()  # of x, the rate over its mean
    assert np.allclose(np.sqrt(stats.line_power[0]), expected, atol=1e-9)


def _pulses(path: Path, rate: np.ndarray, per_bin: int, unit_ms: float = 1.0) -> None:
    """``rate`` as protons per pulse, ``per_bin`` pulses per 0.1 ms bin."""
    dt = 0.1 / per_bin
    t = np.arange(rate.size * per_bin) * dt
    counts = np.repeat(rate / per_bin, per_bin)
    path.write_text(
        "# a comment\ntime,protons\n"
        + "\n".join(f"{a / unit_ms:.9g} {b:.9g}" for a, b in zip(t, counts))
        + "\n"
    )


def test_spill_files_are_binned_into_the_control_step(tmp_path):
    rate = 1.0 + 0.5 * np.sin(np.arange(200) / 7.0)
    _pulses(tmp_path / "fine.txt", rate, 7)
    assert np.allclose(read_spill(tmp_path / "fine.txt", SpillFormat(), 0.1).rate, rate)
    _pulses(tmp_path / "seconds.txt", rate, 3, unit_ms=1000.0)
    assert np.allclose(
        read_spill(tmp_path / "seconds.txt", SpillFormat(time_unit="s"), 0.1).rate, rate
    )
    (tmp_path / "one.csv").write_text("\n".join(f"{v / 4:.12g}" for v in np.repeat(rate, 4)))
    one = read_spill(tmp_path / "one.csv", SpillFormat(bin_ms=0.025), 0.1)
    assert np.allclose(one.rate, rate)
    # sampling coarser than the bin: the rate interpolated, a straight line kept straight
    t = np.arange(0, 20.0, 0.3)
    (tmp_path / "coarse.txt").write_text("\n".join(f"{a:.6f},{1 + a / 20:.9f}" for a in t))
    coarse = read_spill(tmp_path / "coarse.txt", SpillFormat(quantity="rate"), 0.1)
    centres = (np.arange(coarse.rate.size) + 0.5) * 0.1
    inside = centres < t[-1]
    assert np.allclose(coarse.rate[inside], 1 + centres[inside] / 20, atol=1e-9)
    (tmp_path / "written.txt").write_text(spill_text(rate, 0.1, ["made by a test"]))
    assert np.allclose(read_spill(tmp_path / "written.txt", SpillFormat(), 0.1).rate, rate)


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


ROUND_TRIP_SPILLS = 64
"""Measured spills of the round trip (settings 0..63)."""
SDF_PULLS, SHARE_PULLS = 3.0, 4.0
"""The round trip's tolerances in standard errors of N measured spills' statistic (issue
35): measured over 15 round trips of other settings (32, 64 and 128 spills), the median
SDF's gap to the preset had an rms of 0.7 of its standard error (at most 1.5), the band
shares' up to 3.1 of theirs; a fixed 0.01 on the SDF was 0.4 of one standard error at 32
spills, failed 4 of 7 such draws and passed the test's own by a gap of 0.0095."""


def _fitted_pull(header: str, statistic: str) -> float:
    """The pull the header lists for ``statistic`` ((fitted - measured) / standard error)."""
    line = next(line for line in header.splitlines() if line.startswith(f"#   {statistic}:"))
    return float(line.rsplit(",", 1)[1])


@pytest.mark.parametrize("preset", ["mu2e", "pathological"])
def test_spills_calibrated_back_give_the_preset(preset, tmp_path, monkeypatch, capsys):
    """64 spills of distinct settings out of ``spills``, through ``calibrate``: the fit
    reproduces their median SDF within 3 of its standard errors, and the fitted preset's
    median SDF is within ``SDF_PULLS`` and its band shares within ``SHARE_PULLS`` standard
    errors (of 64 spills' statistic: the sampling error of the measured spills, which the fit
    cannot remove) of the preset's, both simulated on the same 512 spills of other settings;
    each line found and its median amplitude within 15 %."""
    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)
    results = f"results_dir={tmp_path / 'results'}"
    out = tmp_path / "spills" / "spill.txt"
    out.parent.mkdir()
    n = ROUND_TRIP_SPILLS
    assert main(["spills", f"sim={preset}", results, "--out", str(out), "--spills", str(n)]) == 0
    files = sorted(out.parent.glob("spill_*.txt"))
    assert len(files) == n
    name = f"rt_{preset}"
    assert main(["calibrate", *map(str, files), "--name", name, results, *SHRUNK]) == 0
    fitted_path = tmp_path / "conf" / "sim" / f"{name}.yaml"
    header = fitted_path.read_text()
    assert files[0].name in header and "sha256" in header and "chi2" in header
    fitted = load_sim_config(name)  # found by the search path, a valid preset
    truth = load_sim_config(preset)
    assert fitted.ripple_hz == truth.ripple_hz
    # the override that moves the resonator rows onto the fitted lines, in the header and
    # said by the command; it composes to exactly those lines
    quoted = next(w for w in header.split() if w.startswith("'state.resonator_hz="))
    assert f"sim={name} {quoted}" in capsys.readouterr().out  # quoted: [..] is a shell glob
    override = shlex.split(quoted)[0]
    _, run = compose_run([f"sim={name}", "experiment=resonator", override])
    assert run.state.resonator_hz == fitted.ripple_hz and run.sim.ripple_hz == fitted.ripple_hz
    ratio = np.asarray(fitted.ripple_tune) / np.asarray(truth.ripple_tune)
    print(f"{preset}: fitted / preset line amplitudes {np.round(ratio, 3)}")
    assert np.all(np.abs(ratio - 1.0) <= 0.15), ratio
    episodes = [Episode(5_000 + s, Purpose.EVAL, 0) for s in range(512)]
    analyser = SpectrumAnalyser(truth.n_steps, truth.step_ms, truth.fill_bins, (60.0,))
    a = analyser.statistics(unregulated_spills(truth, episodes))
    b = analyser.statistics(unregulated_spills(fitted, episodes))
    sdf_gap = float(np.median(b.sdf) - np.median(a.sdf))
    share_gap = b.shares.mean(axis=0) - a.shares.mean(axis=0)
    # standard errors of n spills' median SDF (sqrt(pi / 2) sigma / sqrt(n)) and mean shares
    sdf_error = math.sqrt(math.pi / 2.0) * float(a.sdf.std()) / math.sqrt(n)
    share_error = a.shares.std(axis=0) / math.sqrt(n)
    pull = _fitted_pull(header, "median SDF")
    print(
        f"{preset}: median SDF gap {sdf_gap:+.4f} = {sdf_gap / sdf_error:+.2f} standard errors "
        f"({sdf_error:.4f}), band share gaps {np.round(share_gap / share_error, 2)} standard "
        f"errors; the fit's own median SDF pull {pull:+.2f}"
    )
    assert abs(pull) <= 3.0
    assert abs(sdf_gap) <= SDF_PULLS * sdf_error
    assert np.all(np.abs(share_gap) <= SHARE_PULLS * share_error)
    table = tmp_path / "results" / "tables" / "calibration" / f"{name}.csv"
    assert "ripple_tune[60 Hz]" in table.read_text()
    assert (tmp_path / "results" / "figures" / "calibration" / f"{name}.png").stat().st_size > 0


def test_the_resonator_override_names_the_fitted_lines_not_the_states():
    """On lines the state presets do not have (the reference pathological spill's), the
    override composes the resonator rows' bank onto exactly them."""
    sim = replace(load_sim_config("mu2e"), ripple_hz=[420.0, 960.0], ripple_tune=[2e-5, 8e-6])
    override = resonator_override(sim)
    assert override == "state.resonator_hz=[420.0,960.0]"
    _, run = compose_run(["experiment=resonator", override])
    assert run.state.resonator_hz == [420.0, 960.0]
    assert resonator_override(replace(sim, ripple_hz=[], ripple_tune=[])) == ""


# ------------------------------------------------------------------------- bad input


def _write_spills(directory: Path, n: int) -> list[Path]:
    rate = unregulated_spills(
        load_sim_config("mu2e"), [Episode(s, Purpose.EVAL, 0) for s in range(n)]
    )
    paths = []
    for i, r in enumerate(rate):
        path = directory / f"good_{i}.txt"
        path.write_text(spill_text(r, 0.1, ["a good spill"]))
        paths.append(path)
    return paths


def _refused(capsys, args: list[str], root: Path, *needles: str, after_fit: bool = False) -> str:
    """``calibrate args`` exits 2 with one line holding every needle, and writes nothing.
    ``after_fit``: the fit's progress lines come first, the error is the one last line."""
    before = _tree(root)
    capsys.readouterr()
    assert main(["calibrate", *args, f"results_dir={root / 'results'}"]) == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in lines if line.startswith("mu2e-ablate: error:")]
    assert len(errors) == 1 and (after_fit or len(lines) == 1), lines
    err = lines[-1]
    assert err.startswith("mu2e-ablate: error:"), err
    for needle in needles:
        assert needle in err, (needle, err)
    assert _tree(root) == before
    return err


def _lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def workdir(tmp_path, monkeypatch) -> Path:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MU2E_CONF_DIR", raising=False)
    return tmp_path


def test_a_missing_or_empty_file_is_one_line(workdir, capsys):
    _refused(
        capsys, [str(workdir / "nothing.txt")], workdir, "nothing.txt", "no such file", "accepted"
    )
    empty = _lines(workdir / "empty.txt", ["# only a comment", ""])
    _refused(capsys, [str(empty)], workdir, "empty.txt", "holds no samples", "accepted")


def test_a_non_numeric_or_non_finite_value_names_its_line(workdir, capsys):
    good = [f"{0.1 * k:.1f} 5" for k in range(200)]
    word = _lines(workdir / "word.txt", ["time counts", *good[:7], "0.7 five", *good[8:]])
    _refused(capsys, [str(word)], workdir, "word.txt:9", "'five' is not a number", "accepted")
    nan = _lines(workdir / "nan.txt", [*good[:3], "0.3 nan", *good[4:]])
    _refused(capsys, [str(nan)], workdir, "nan.txt:4", "non-finite", "accepted finite")
    inf = _lines(workdir / "inf.txt", [*good[:50], "5.0 inf", *good[51:]])
    _refused(capsys, [str(inf)], workdir, "inf.txt:51", "non-finite")


def test_times_that_do_not_increase_name_their_line(workdir, capsys):
    lines = [f"{0.1 * k:.1f} 5" for k in range(200)]
    lines[120] = lines[119]
    repeated = _lines(workdir / "repeated.txt", lines)
    _refused(
        capsys,
        [str(repeated)],
        workdir,
        "repeated.txt:121",
        "does not increase",
        "accepted strictly",
    )


def test_a_short_spill_or_a_bin_width_off_the_step_is_one_line(workdir, capsys):
    short = _lines(workdir / "short.txt", [f"{0.1 * k:.1f} 5" for k in range(99)])
    _refused(capsys, [str(short)], workdir, "short.txt", "9.9 ms", "at least 10 ms")
    one = _lines(workdir / "one.txt", ["5"] * 2000)
    _refused(
        capsys, [str(one), "--bin-ms", "0.03"], workdir, "one.txt", "does not divide", "accepted"
    )
    _refused(capsys, [str(one), "--bin-ms", "0.001"], workdir, "one.txt", "a spill of 2 ms")


def test_a_name_that_shadows_a_package_preset_or_holds_a_path_is_refused(workdir, capsys):
    from mu2e_ablate.studies.calibrate import preset_path

    good = _write_spills(workdir, 1)
    _refused(capsys, [str(good[0]), "--name", "mu2e"], workdir, "shadow", "sim=mu2e", "--force")
    assert preset_path("mu2e", force=True) == workdir / "conf" / "sim" / "mu2e.yaml"
    for name in ("a/b", "../up", "x\\y"):
        _refused(capsys, [str(good[0]), "--name", name], workdir, "holds a path", "accepted")
    _refused(capsys, [str(good[0]), "--name", "-x"], workdir, "invalid")
    mine = workdir / "conf" / "sim" / "mine.yaml"
    mine.parent.mkdir(parents=True)
    mine.write_text("# written by hand\nname: mine\n")
    _refused(capsys, [str(good[0]), "--name", "mine"], workdir, "not written by calibrate")


def test_a_fit_that_does_not_converge_says_so_and_writes_nothing_unless_asked(workdir, capsys):
    good = _write_spills(workdir, 2)
    args = [*map(str, good), "--name", "short", "--max-evaluations", "1", "--sim-spills", "32"]
    err = _refused(
        capsys, args, workdir, "did not converge", "chi2", "--accept-unconverged", after_fit=True
    )
    assert "nothing written" in err
    assert main(["calibrate", *args, "--accept-unconverged", f"results_dir={workdir / 'r'}"]) == 0
    written = (workdir / "conf" / "sim" / "short.yaml").read_text()
    assert "NOT converged" in written.splitlines()[0]


def test_spills_regulated_by_the_tuned_pid_are_flatter(pid_results, tmp_path, capsys):
    """``spills --controller pid`` regulates the same spills with the run's tuned PID (the
    gains of ``pid_results``, tuned at the tiny budget): every spill's SDF rises."""
    import shutil

    from budgets import TINY

    from mu2e_ablate.calibration.spill_file import read_spills
    from mu2e_ablate.task.metrics import sdf_numpy

    results = tmp_path / "results"
    shutil.copytree(pid_results, results)
    scores = {}
    for controller in ("noise", "pid"):
        out = tmp_path / controller / "s.txt"
        out.parent.mkdir()
        args = ["spills", f"results_dir={results}", *TINY, "--out", str(out), "--spills", "3"]
        assert main([*args, "--controller", controller]) == 0
        files = sorted(out.parent.glob("s_*.txt"))
        assert [f.name for f in files] == ["s_000.txt", "s_001.txt", "s_002.txt"]
        assert f"controller={controller}" in files[0].read_text()
        rates = [s.rate for s in read_spills(files, SpillFormat(), 0.1)]
        scores[controller] = sdf_numpy(np.stack(rates), 5)
    assert np.all(scores["pid"] > scores["noise"] + 0.05), scores
    capsys.readouterr()
    assert main(["spills", "--out", str(tmp_path), "--spills", "2"]) == EXIT_BAD_INPUT
    assert "is a directory" in capsys.readouterr().err


def test_spills_of_one_setting_give_its_jitter(tmp_path, monkeypatch):
    """32 spills of one mu2e setting (``spills --setting 3``) through ``calibrate
    --one-setting``: the spill-to-spill jitter estimated (amplitude 0.1, phase 0.2 rad,
    timing 0.05 ms in the preset) within 40 %, each with an uncertainty; the spreads between
    settings left at the base preset's, with the reason."""
    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MU2E_CONF_DIR", raising=False)
    results = f"results_dir={tmp_path / 'results'}"
    out = tmp_path / "s.txt"
    assert main(["spills", results, "--setting", "3", "--spills", "32", "--out", str(out)]) == 0
    files = sorted(tmp_path.glob("s_*.txt"))
    assert "setting_seed=3" in files[5].read_text()
    args = ["calibrate", *map(str, files), "--one-setting", "--name", "day", results]
    assert main([*args, "--sim-spills", "64", "--max-harmonic", "12"]) == 0
    fitted, truth = load_sim_config("day"), load_sim_config("mu2e")
    for key in ("episode_amplitude_jitter", "episode_phase_jitter", "episode_timing_jitter_ms"):
        ratio = getattr(fitted, key) / getattr(truth, key)
        print(f"{key}: {getattr(fitted, key):.4g} ({ratio:.2f} of the preset's)")
        assert 0.6 <= ratio <= 1.4, (key, ratio)
    table = (tmp_path / "results" / "tables" / "calibration" / "day.csv").read_text()
    row = next(line for line in table.splitlines() if line.startswith("episode_phase_jitter"))
    assert row.split(",")[4] == "fitted" and float(row.split(",")[2]) > 0
    header = (tmp_path / "conf" / "sim" / "day.yaml").read_text()
    assert "ripple_line_sigma: the spills are of one setting" in header
    assert (fitted.ripple_line_sigma, fitted.ripple_overall_sigma) == (0.35, 0.3)


@pytest.mark.parametrize("command", ["calibrate", "spills"])
def test_help_of_calibrate_and_spills_is_their_usage(command, workdir, capsys):
    assert main([command, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: mu2e-ablate {command} ")
    assert ("--out FILE" if command == "spills" else "--name NAME") in out
    assert _tree(workdir) == []
