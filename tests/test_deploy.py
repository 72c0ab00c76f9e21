"""Controllers that leave the simulator: the fixed-point arithmetic, the emulation against
the float step and the torch controllers, the generated C checked bit for bit, the export
and quantize commands on trained records, and their refusals."""

import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from budgets import TINY, TRAINED_ROWS

from mu2e_ablate.config.presets import load_sim_config, resolve_state
from mu2e_ablate.controllers.linear import LinearController
from mu2e_ablate.controllers.pid import PidController, PidGains
from mu2e_ablate.deploy.bundle import write_bundle
from mu2e_ablate.deploy.c_source import CHECK_COMMAND
from mu2e_ablate.deploy.emulate import FixedStep, FloatStep, closed_loop
from mu2e_ablate.deploy.formats import QFormat, coefficient_format, saturate, shift_round
from mu2e_ablate.deploy.plan import WordLengths, fixed_plan
from mu2e_ablate.deploy.program import build_program
from mu2e_ablate.deploy.spec import linear_spec, pid_spec
from mu2e_ablate.sim import draw_disturbance
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.evaluate import heldout_episodes, simulate

GAINS = PidGains(kp=-0.0052, ki=0.0195, kd=0.0178)
"""Gains of the size the tuning gives on ``sim=mu2e`` (a stable loop)."""
PIDR_WEIGHTS = [-0.0011, 0.1328, 0.0157, 0.0390, 0.0651, 0.0653, 0.0065, 0.0466]
PIDR_WEIGHTS += [-0.0317, 0.0455, -0.0111, 0.0296, 0.0202, -0.0220]
"""PID+R weights of the size its tuning gives (P, I, D, Act, then the taps, 60-720 Hz)."""


@pytest.fixture(scope="module")
def sim():
    return load_sim_config("mu2e", dtype="float64")


def _common(sim):
    return {"step_ms": sim.step_ms, "fill_bins": sim.fill_bins, "latency_steps": sim.latency_steps}


@pytest.fixture(scope="module")
def pidr(sim):
    state = resolve_state("pid_act_res")
    bank = feat.resonator_bank(state, sim)
    spec = linear_spec(PIDR_WEIGHTS, -0.068, state.features, bank, **_common(sim))
    torch_controller = LinearController(
        torch.tensor(PIDR_WEIGHTS, dtype=torch.float64),
        torch.tensor(-0.068, dtype=torch.float64),
        state.features,
        bank,
    )
    return spec, torch_controller


def words(bits: int) -> WordLengths:
    acc = min(max(48, 2 * bits + 8), 62) if bits <= 32 else 128
    return WordLengths(data_bits=bits, coef_bits=bits, acc_bits=acc)


# ------------------------------------------------------------------ the integer operations


def test_rounding_and_saturation_at_the_edges():
    # half up: floor(v / 2^s + 1/2), also for negative v; truncate: floor(v / 2^s).
    v = np.array([-5, -3, -2, -1, 0, 1, 2, 3, 5], dtype=np.int64)
    assert shift_round(v, 1, "half_up").tolist() == [-2, -1, -1, 0, 0, 1, 1, 2, 3]
    assert shift_round(v, 1, "truncate").tolist() == [-3, -2, -1, -1, 0, 0, 1, 1, 2]
    assert shift_round(v, -2, "half_up").tolist() == (v * 4).tolist()
    assert saturate(np.array([-200, -129, -128, 127, 128, 900]), 8).tolist() == [
        -128, -128, -128, 127, 127, 127,
    ]  # fmt: skip
    q = QFormat(8, 4)  # [-8, 8) in steps of 1/16
    assert [q.code(v) for v in (2.5 / 16, -2.5 / 16, 7.99, 8.0, -8.0, -9.0)] == [
        3,
        -2,
        127,
        127,
        -128,
        -128,
    ]
    assert q.codes(np.array([2.5 / 16, 100.0])).tolist() == [3, 127]
    # A coefficient keeps all its bits: 1e-4 in 18 bits is a code near 2^17, not 0.
    f = coefficient_format(1e-4, 18)
    assert 2**16 <= f.code(1e-4) < 2**17 and abs(f.value(f.code(1e-4)) - 1e-4) < 1e-4 * 2**-15
    # A value that would round up to 2^17 at frac 17 takes frac 16 instead of saturating.
    near = 1 - 2**-19
    f = coefficient_format(near, 18)
    assert f.frac == 16 and math.floor(math.ldexp(near, f.frac) + 0.5) == 2**16


# --------------------------------------------------------------- the emulation, the floats


def test_float_step_is_the_torch_controller_and_64_bits_are_the_float_step(sim, pidr):
    spec, torch_controller = pidr
    episodes = heldout_episodes([0], 3)
    disturbance = draw_disturbance(sim, episodes)
    cases = [
        (pid_spec(GAINS, **_common(sim)), PidController(GAINS)),
        (spec, torch_controller),
    ]
    for controller_spec, reference in cases:
        ref = simulate(sim, episodes, reference)
        for realisation in ("direct", "coupled"):
            step = FloatStep(build_program(controller_spec, realisation))
            trace = closed_loop(sim, disturbance, step)
            assert np.abs(trace.command - ref.command.double().numpy()).max() < 1e-12
            plan = fixed_plan(step.program, step.peaks, words(64))
            fixed = closed_loop(sim, disturbance, FixedStep(plan))
            assert np.abs(fixed.command - trace.command).max() < 1e-9
            # ... and short words do differ (the emulation rounds at all).
            short = fixed_plan(step.program, step.peaks, words(10))
            assert (
                np.abs(
                    closed_loop(sim, disturbance, FixedStep(short)).command - trace.command
                ).max()
                > 1e-4
            )


def test_the_coupled_form_needs_smaller_state_words_and_errs_less(sim, pidr):
    """The direct form's states grow as 1 / sin w at the low lines; the coupled form's do not."""
    spec, _ = pidr
    disturbance = draw_disturbance(sim, heldout_episodes([0], 3))
    peaks, errors = {}, {}
    for realisation in ("direct", "coupled"):
        step = FloatStep(build_program(spec, realisation))
        ref = closed_loop(sim, disturbance, step)
        peaks[realisation] = step.peaks
        plan = fixed_plan(step.program, step.peaks, words(14))
        errors[realisation] = np.abs(
            closed_loop(sim, disturbance, FixedStep(plan)).command - ref.command
        ).max()
    assert peaks["direct"]["r0"] > 10 * max(peaks["coupled"]["u0"], peaks["coupled"]["v0"])  # 60 Hz
    assert errors["coupled"] < errors["direct"]


# --------------------------------------------------------------- the C, bit for bit


def _export(tmp: Path, sim, spec, realisation: str, bits: int) -> Path:
    step = FloatStep(build_program(spec, realisation))
    closed_loop(sim, draw_disturbance(sim, [*heldout_episodes([1], 2)]), step)
    plan = fixed_plan(step.program, step.peaks, words(bits))
    trace = closed_loop(sim, draw_disturbance(sim, heldout_episodes([0], 1)), FixedStep(plan))
    meta = {"run_id": "0" * 12, "controller": "pidr", "code_fingerprint": "test"}
    return write_bundle(
        tmp / f"{realisation}{bits}", plan, meta, trace.sample_codes[0], trace.command_codes[0]
    )


def _check(directory: Path, flags: str = "") -> subprocess.CompletedProcess:
    command = CHECK_COMMAND.replace("-Wall", f"-Wall -Werror {flags}")
    return subprocess.run(command, shell=True, cwd=directory, capture_output=True, text=True)


@pytest.mark.parametrize(
    "realisation,bits",
    [("direct", 10), ("direct", 18), ("coupled", 18), ("coupled", 32), ("direct", 64)],
)
def test_the_c_step_is_the_emulation_bit_for_bit(tmp_path, sim, pidr, realisation, bits):
    directory = _export(tmp_path, sim, pidr[0], realisation, bits)
    proc = _check(directory)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "430 commands identical" in proc.stdout
    floats = _check(directory, "-DMU2E_CTL_FLOAT")
    assert floats.returncode == 0, floats.stdout + floats.stderr


def test_the_check_fails_on_one_changed_command(tmp_path, sim, pidr):
    directory = _export(tmp_path, sim, pidr[0], "direct", 18)
    lines = (directory / "trace.csv").read_text().splitlines()
    step, sample, code, command, flt = lines[200].split(",")
    lines[200] = ",".join([step, sample, code, str(int(command) + 1), flt])
    (directory / "trace.csv").write_text("\n".join(lines) + "\n")
    proc = _check(directory)
    assert proc.returncode == 1
    assert (
        proc.stdout.strip()
        == f"step {step} differs: command word {command}, trace {int(command) + 1}"
    )


def test_an_export_directory_written_by_someone_else_is_refused(tmp_path, sim, pidr):
    from mu2e_ablate.errors import ExportError

    theirs = tmp_path / "direct18"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="was not written by mu2e-ablate export"):
        _export(tmp_path, sim, pidr[0], "direct", 18)
    assert [p.name for p in theirs.iterdir()] == ["notes.txt"]
    # An earlier export's directory is replaced whole.
    first = _export(tmp_path / "x", sim, pidr[0], "direct", 18)
    (first / "stale.txt").write_text("old")
    again = _export(tmp_path / "x", sim, pidr[0], "direct", 18)
    assert not (again / "stale.txt").exists() and (again / "controller.c").is_file()


# --------------------------------------------------------------- the commands on records


@pytest.fixture(scope="module")
def trained(trained_rows, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("deploy") / "results"
    shutil.copytree(trained_rows, root)
    return root


def test_export_writes_every_linear_controller_of_every_record_and_each_checks(trained, capsys):
    from mu2e_ablate.cli import main

    code = main(["export", *TRAINED_ROWS, f"results_dir={trained}", *TINY])
    assert code == 0
    runs = sorted(p.name for p in (trained / "runs").iterdir() if (p / "record.json").is_file())
    exported = sorted(p.name for p in (trained / "exports").iterdir())
    records = {
        json.loads((trained / "runs" / r / "record.json").read_text())["run_id"] for r in runs
    }
    assert set(exported) <= records and len(exported) == 4  # the rows' records, not the ceilings'
    for rid in exported:
        kinds = sorted(p.name for p in (trained / "exports" / rid).iterdir())
        assert kinds == ["agent", "ceiling", "pid", "pidr"]
    one = trained / "exports" / exported[0] / "agent"
    doc = json.loads((one / "controller.json").read_text())
    assert doc["run_id"] == exported[0] and doc["cost"]["multiplies"] >= 3
    assert doc["fixed_point"]["words"]["data_bits"] == 18
    proc = _check(one)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--run", "12345"], "--run '12345' is invalid: accepted a run id of 12 hex digits"),
        (["--run", "0123456789ab"], "run 0123456789ab is not in the request"),
        (["deploy.data_bits=70"], "deploy.data_bits=70 is invalid: accepted an integer in [4, 64]"),
        (["deploy.input_frac_bits=18"], "deploy.input_frac_bits=18 is invalid"),
        (["deploy.rounding=up"], "deploy.rounding='up' is invalid"),
        (["deploy.realisation=lattice"], "deploy.realisation='lattice' is invalid"),
    ],
)
def test_bad_export_input_is_one_line_exit_2_and_writes_nothing(
    trained_rows, tmp_path, capsys, extra, message
):
    from mu2e_ablate.cli import main

    where = tmp_path / "results"
    shutil.copytree(trained_rows, where)
    before = sorted(str(p.relative_to(where)) for p in where.rglob("*"))
    code = main(["export", *TRAINED_ROWS, f"results_dir={where}", *TINY, *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and message in err, err
    assert sorted(str(p.relative_to(where)) for p in where.rglob("*")) == before


def test_quantize_tables_every_controller_and_a_rerun_scores_nothing(trained, capsys):
    from mu2e_ablate.cli import main

    args = ["quantize", *TRAINED_ROWS, f"results_dir={trained}", *TINY, "deploy.word_bits=[10,18]"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "4 to score" in first
    builds = int(first.split("(")[-1].split(" fixed-point builds")[0])
    import pandas as pd

    frame = pd.read_csv(trained / "tables" / "quantization.csv")
    needed = {
        "row",
        "controller",
        "word_bits",
        "sdf_float_mean",
        "sdf_fixed_mean",
        "loss_pct_mean",
        "loss_pct_ci_low",
        "loss_pct_ci_high",
    }
    assert needed <= set(frame.columns)
    assert set(frame["controller"]) == {"agent", "ceiling", "PID", "PID+R"}
    assert set(frame["word_bits"]) == {10, 18}
    # The resonator rows' controllers are scored in both realisations, the PID in one.
    assert set(frame[frame["controller"] == "PID+R"]["realisation"]) == {"direct", "coupled"}
    assert set(frame[frame["controller"] == "PID"]["realisation"]) == {"direct"}
    loss = 100 * (frame["sdf_float_mean"] - frame["sdf_fixed_mean"]) / frame["sdf_float_mean"]
    assert np.allclose(loss, frame["loss_pct_mean"], rtol=0.1, atol=1e-3)  # a mean of ratios
    assert (trained / "figures" / "quantization.png").is_file()
    assert main(args) == 0
    assert "4 records scored before, 0 to score" in capsys.readouterr().out
    # A longer list scores only what is missing: one word length of three.
    assert main([*args[:-1], "deploy.word_bits=[10,18,24]"]) == 0
    out = capsys.readouterr().out
    assert "0 records scored before, 4 to score" in out
    assert f"({builds // 2} fixed-point builds)" in out and builds % 2 == 0


def test_export_of_a_planned_run_without_a_done_record_is_refused(trained_rows, tmp_path, capsys):
    from mu2e_ablate.cli import main

    where = tmp_path / "results"
    shutil.copytree(trained_rows, where)
    # A row's record (PPO), not a ceiling's (BPTT, not in the request's rows).
    record = next(
        p
        for p in sorted((where / "runs").glob("*/record.json"))
        if json.loads(p.read_text())["algo"] == "ppo"
    )
    rid = json.loads(record.read_text())["run_id"]
    record.unlink()
    code = main(["export", *TRAINED_ROWS, f"results_dir={where}", *TINY, "--run", rid])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and f"run {rid} is planned but has no done record" in err
    assert not (where / "exports").exists()


def test_robustness_scores_the_fixed_point_builds_on_every_shift(trained, capsys):
    """Each (record, shift) entry holds the deploy build's SDF of every exportable controller;
    on the nominal simulator at 18 bits it keeps the float SDF to 0.1 %."""
    from mu2e_ablate.cli import main

    shifts = "robustness.shifts=[nominal,latency_plus1]"
    assert main(["robustness", *TRAINED_ROWS, f"results_dir={trained}", *TINY, shifts]) == 0
    entries = [json.loads(p.read_text()) for p in (trained / "robustness").glob("*/*.json")]
    assert len(entries) == 8
    for entry in entries:
        assert entry["deploy"]["data_bits"] == 18
        for kind in ("agent", "ceiling", "pid", "pidr"):
            fixed, flt = entry[f"sdf_{kind}_fixed"], entry[f"sdf_{kind}"]
            assert fixed != flt and abs(fixed - flt) / flt < 1e-3, (kind, fixed, flt)
    text = (trained / "tables" / "robustness.md").read_text()
    assert "SDF lost by each controller's fixed-point build" in text
    # Another build is another entry: scored again, not read from the cache.
    args = [
        "robustness",
        *TRAINED_ROWS,
        f"results_dir={trained}",
        *TINY,
        shifts,
        "deploy.data_bits=12",
        "deploy.input_frac_bits=9",
        "deploy.output_frac_bits=10",
    ]
    capsys.readouterr()
    assert main(args) == 0
    assert "0 scored before, 8 to score" in capsys.readouterr().out


def test_min_bits_is_the_shortest_word_from_which_every_longer_one_is_within_target():
    from mu2e_ablate.report.quantization import _min_bits

    bits = np.array([16, 10, 14, 12])  # any order
    assert _min_bits(bits, np.array([0.01, 5.0, 0.2, 0.05])) == 16  # 12 passes, 14 does not
    assert _min_bits(bits, np.array([0.01, 0.1, 0.0, -0.02])) == 10  # the target itself passes
    assert np.isnan(_min_bits(bits, np.array([0.5, 5.0, 0.2, 0.3])))


def test_the_c_step_is_the_emulation_at_the_edges_of_the_input(tmp_path, sim, pidr):
    """Samples at the input word's lowest and highest codes and jumps between them: every
    saturation and clip of the step is reached, and the C still agrees."""
    spec = pidr[0]
    for realisation, bits in (("direct", 12), ("coupled", 18), ("direct", 32)):
        step = FloatStep(build_program(spec, realisation))
        closed_loop(sim, draw_disturbance(sim, heldout_episodes([1], 2)), step)
        plan = fixed_plan(step.program, step.peaks, words(bits))
        x = plan.formats["x"]
        rng = np.random.default_rng(bits)
        codes = rng.integers(x.lo, x.hi, 430, endpoint=True)
        codes[rng.random(430) < 0.2] = x.lo
        codes[rng.random(430) < 0.2] = x.hi
        replay = FixedStep(plan)
        replay.reset(1)
        commands = []
        for t in range(430):
            if t:
                replay.observe(np.array([codes[t - 1]]))
            commands.append(int(replay.command()[0]))
        assert {min(commands), max(commands)} & {-plan.clip, plan.clip}  # a clip is reached
        meta = {"run_id": "0" * 12, "controller": "pidr", "code_fingerprint": "test"}
        directory = write_bundle(
            tmp_path / f"{realisation}{bits}", plan, meta, codes, np.array(commands)
        )
        proc = _check(directory)
        assert proc.returncode == 0, proc.stdout + proc.stderr
