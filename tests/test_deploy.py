"""Controllers that leave the simulator: the fixed-point arithmetic, the emulation against
the float step and the torch controllers, the generated C checked bit for bit, the export
and quantize commands on trained records, and their refusals."""

import dataclasses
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


META = {"run_id": "0" * 12, "controller": "pidr", "code_fingerprint": "test"}


def ranged_plan(sim, spec, realisation: str, word_lengths: WordLengths):
    """``spec``'s fixed-point build, its state words sized on 2 spills (as ``export`` does)."""
    step = FloatStep(build_program(spec, realisation))
    closed_loop(sim, draw_disturbance(sim, [*heldout_episodes([1], 2)]), step)
    return fixed_plan(step.program, step.peaks, word_lengths)


def replay(plan, codes: np.ndarray) -> np.ndarray:
    """The emulation's command words open loop on the sample words ``codes`` (as check.c)."""
    step = FixedStep(plan)
    step.reset(1)
    commands = []
    for t in range(len(codes)):
        if t:
            step.observe(np.array([codes[t - 1]]))
        commands.append(int(step.command()[0]))
    return np.array(commands)


def rail_codes(plan, seed: int, n: int = 430) -> np.ndarray:
    """Sample words drawn over the whole input word, 20 % each at its lowest and highest
    code: every saturation and clip of the step is reached."""
    x = plan.formats["x"]
    rng = np.random.default_rng(seed)
    codes = rng.integers(x.lo, x.hi, n, endpoint=True)
    codes[rng.random(n) < 0.2] = x.lo
    codes[rng.random(n) < 0.2] = x.hi
    return codes


def _export(
    tmp: Path, sim, spec, realisation: str, bits: int, *, rails: bool = False, meta=None, **kw
) -> Path:
    """A bundle of ``spec`` at ``bits``: its trace one held-out spill in the loop, or with
    ``rails`` the emulation open loop on ``rail_codes``; ``kw``: other word settings."""
    plan = ranged_plan(sim, spec, realisation, dataclasses.replace(words(bits), **kw))
    if rails:
        samples = rail_codes(plan, bits)
        commands = replay(plan, samples)
    else:
        trace = closed_loop(sim, draw_disturbance(sim, heldout_episodes([0], 1)), FixedStep(plan))
        assert trace.sample_codes is not None and trace.command_codes is not None
        assert trace.sample_codes.shape == trace.command_codes.shape == (1, sim.n_steps)
        samples, commands = trace.sample_codes[0], trace.command_codes[0]
    return write_bundle(tmp / f"{realisation}{bits}", plan, meta or META, samples, commands)


def every_kind_spec(sim):
    """A linear controller over every feature kind: P, I, D, Act, CD, Over1 and the five
    resonators (PID+R's weights, CD's and Over1's of the size of the cd_over1 rows')."""
    bank = feat.resonator_bank(resolve_state("pid_act_res"), sim)
    names = ["P", "I", "D", "Act", "CD", "Over1", feat.RESONATOR_TOKEN]
    weights = PIDR_WEIGHTS[:4] + [0.021, -0.047] + PIDR_WEIGHTS[4:]
    return linear_spec(weights, -0.068, names, bank, **_common(sim))


def state_specs(sim) -> dict[str, object]:
    """A controller of each state set of conf/state (pid as the tuned PID's form, the
    others linear), and ``every_kind_spec``."""
    pidr_state = resolve_state("pid_act_res")
    bank = feat.resonator_bank(pidr_state, sim)
    cd = resolve_state("cd_over1").features  # CD, Over1, P, Act
    return {
        "pid": pid_spec(GAINS, **_common(sim)),
        "pid_act": linear_spec(
            PIDR_WEIGHTS[:4], -0.068, resolve_state("pid_act").features, None, **_common(sim)
        ),
        "cd_over1": linear_spec([0.021, -0.047, -0.011, 0.039], 0.02, cd, None, **_common(sim)),
        "pid_act_res": linear_spec(PIDR_WEIGHTS, -0.068, pidr_state.features, bank, **_common(sim)),
        "every": every_kind_spec(sim),
    }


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


def _not_json(value, path: str = "") -> list[str]:
    """The paths in ``value`` that JSON cannot hold as they are (json.dumps would raise)."""
    if isinstance(value, dict):
        return [f"{path}/{k!r}" for k in value if not isinstance(k, str)] + [
            p for k, v in value.items() for p in _not_json(v, f"{path}/{k}")
        ]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _not_json(v, f"{path}/{i}")]
    return [] if value is None or type(value) in (bool, int, float, str) else [path]


def test_every_controller_kind_has_every_word_state_and_json_field(sim):
    """What a bundle is made of, asserted before it is used (each of these, missing, made
    the C and interpreter tests crash rather than fail): a word for every signal, a zero
    for every state word the step reads, controller.json's sections JSON as they are, the
    loop's words, and Python integers for the words of a wide build."""
    from mu2e_ablate.deploy.cost import step_cost
    from mu2e_ablate.deploy.plan import step_section

    for name, spec in state_specs(sim).items():
        for realisation in ("direct", "coupled"):
            plan = ranged_plan(sim, spec, realisation, words(18))
            signals = {"x", "e", "prev_e", "rate", "prev_rate", "D", "CD", "Over1", "act"}
            read = {t.signal for d in plan.dots for t in d.terms}
            assert signals | read <= set(plan.formats), (name, set(plan.formats))
            kept = read - {"D", "CD", "Over1"}
            for step in (FixedStep(plan), FloatStep(plan.program)):
                step.reset(2)
                assert kept | {"e", "prev_e", "rate", "prev_rate", "act"} <= set(step.v), name
            for section in (plan.describe(), step_section(plan), step_cost(plan).to_json()):
                assert _not_json(section) == [], (name, _not_json(section))
    trace = closed_loop(sim, draw_disturbance(sim, heldout_episodes([0], 2)), FixedStep(plan))
    assert trace.sample_codes is not None and trace.command_codes is not None
    assert trace.sample_codes.shape == trace.command_codes.shape == (2, sim.n_steps)
    wide = QFormat(64, 40).codes(np.array([1.5, -1e30, 2.0**-41]), object)
    assert [type(v) for v in wide] == [int] * 3 and wide.tolist() == [3 << 39, -(1 << 63), 1]


def test_the_cost_of_a_step_is_the_documented_one(sim):
    """docs/deployment.md's table: multiplies, adds, divides, state words and latency."""
    from mu2e_ablate.deploy.cost import step_cost

    specs = state_specs(sim)
    want = {
        # (controller, realisation): (multiplies, adds, divides, state words, pipelined ns)
        ("pid", "direct"): (3, 5, 0, 3, 36.0),
        ("pid_act", "direct"): (4, 7, 0, 4, 40.0),
        ("cd_over1", "direct"): (4, 8, 1, 6, 104.0),
        ("pid_act_res", "direct"): (24, 27, 0, 14, 52.0),
        ("pid_act_res", "coupled"): (34, 32, 0, 14, 52.0),
    }
    for (name, realisation), expected in want.items():
        c = step_cost(ranged_plan(sim, specs[name], realisation, words(18)))
        got = (c.multiplies, c.adds, c.divides, c.state_words, c.pipelined_ns)
        assert got == expected, (name, realisation, got)
        assert c.serial_ns >= c.pipelined_ns and c.loop_period_us == 100.0


HOSTILE = {
    "run_id": 'ab*/ int x; /* "q" \\ \n#define N 1',
    "controller": "pidr*/\r\n`code` ??/ é",
    "code_fingerprint": "f*/\\",
}
"""Outside text that would end a C comment, start a line, splice one or break the README."""


def test_write_bundle_refuses_a_trace_that_is_not_the_emulations_own(tmp_path, sim, pidr):
    plan = ranged_plan(sim, pidr[0], "direct", words(18))
    codes = rail_codes(plan, 18)
    commands = replay(plan, codes)
    commands[200] += 1
    with pytest.raises(AssertionError, match="trace step 200: replay gives"):
        write_bundle(tmp_path / "bundle", plan, META, codes, commands)
    assert not (tmp_path / "bundle").exists()


def test_every_signal_kind_of_the_c_is_the_emulation_and_outside_text_stays_in_its_comment(
    tmp_path, sim
):
    """P, I, D, Act, CD, Over1 and the resonators in one controller, at the input's rails
    (CD and D saturate, Over1 moves), with a name and run id that would break a comment or
    the README: the C compiles without a warning and agrees bit for bit; its float build
    agrees to 1e-12 and refuses a trace whose float command is off by 1e-9."""
    directory = _export(
        tmp_path, sim, every_kind_spec(sim), "coupled", 18, rails=True, meta=HOSTILE
    )
    for name in ("controller.c", "controller.h"):
        text = (directory / name).read_text()
        first, second = text.splitlines()[:2]
        assert first.startswith("/* mu2e-ablate export: run ab*\\/ int x;") and first.endswith(
            " */"
        )
        assert first.count("*/") == 1 and "/*" not in first[2:], first
        assert not second.startswith("#define N")
    lines = (directory / "README.md").read_text().splitlines()
    assert lines[0] == (
        '# Exported spill regulator: run ` ab*/ int x; /* "q" \\\\ \\n#define N 1 `, '
        "`` pidr*/\\r\\n`code` ??/ \\xe9 ``"
    )
    assert lines[1] == "" and lines[2].startswith("Written by `mu2e-ablate export`")
    proc = _check(directory)
    assert proc.returncode == 0 and "430 commands identical" in proc.stdout, (
        proc.stdout + proc.stderr
    )
    # The float build, compiled once, on its trace and on one float command moved by 1e-9.
    flags = CHECK_COMMAND.split(" && ")[0].replace("-Wall", "-Wall -Werror -DMU2E_CTL_FLOAT")
    build = subprocess.run(flags, shell=True, cwd=directory, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    rows = (directory / "trace.csv").read_text().splitlines()
    step, sample, code, command, flt = rows[301].split(",")
    rows[301] = ",".join([step, sample, code, command, repr(float(flt) + 1e-9)])
    (directory / "moved.csv").write_text("\n".join(rows) + "\n")
    runs = [
        subprocess.run(["./check", trace], cwd=directory, capture_output=True, text=True)
        for trace in ("trace.csv", "moved.csv")
    ]
    assert runs[0].returncode == 0 and "430 commands identical" in runs[0].stdout, runs[0].stdout
    assert runs[1].returncode == 1 and runs[1].stdout.startswith(
        f"step {step} differs: float command "
    ), runs[1].stdout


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

    frame = pd.read_csv(trained / "tables" / "multirun_quantization.csv")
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
    assert (trained / "figures" / "multirun" / "quantization.png").is_file()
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
        codes = rail_codes(plan, bits)
        commands = replay(plan, codes)
        assert {min(commands), max(commands)} & {-plan.clip, plan.clip}  # a clip is reached
        directory = write_bundle(tmp_path / f"{realisation}{bits}", plan, META, codes, commands)
        proc = _check(directory)
        assert proc.returncode == 0, proc.stdout + proc.stderr
