"""Robustness: trained controllers scored on shifted simulators, untrained and untuned."""

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
from budgets import TINY, TRAINED_ROWS

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.sim import draw_disturbance, make_model
from mu2e_ablate.sim.disturbance import substep_times_ms
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.sim.shifts import load_shift, parse_shift, shifted_disturbance, shifted_sim
from mu2e_ablate.sim.tracking import TrackingSpillModel
from mu2e_ablate.task.evaluate import heldout_episodes

ROWS = TRAINED_ROWS
"""The request: two rows (the neuralized PID and the resonator actor), two seeds."""


@pytest.fixture(scope="module")
def trained(trained_rows, tmp_path_factory) -> Path:
    """A copy of the session's results dir with the done records of ``ROWS`` (tiny budgets)
    and their ceilings: the robustness scores are written beside them."""
    root = tmp_path_factory.mktemp("robustness") / "results"
    shutil.copytree(trained_rows, root)
    return root


SHIFTS = "robustness.shifts=[nominal,tracking]"
"""The nominal simulator and another backend: the reduced model's shifts through the command
line are test_deploy's (``latency_plus1``, the fixed-point builds on every shift) and
test_examples' (README's ``robustness``)."""
RANGE = "deploy.range_spills=1"
"""The fixed-point builds' state words sized on one training spill, not 8: no assertion here
reads their SDFs (test_deploy's robustness test does, at the preset's 8)."""


def entries(results: Path) -> dict[tuple[str, str], dict]:
    out = {}
    for path in (results / "robustness").glob("*/*.json"):
        entry = json.loads(path.read_text())
        out[(entry["shift"], entry["record"]["run_id"])] = entry
    return out


def records(results: Path) -> dict[str, dict]:
    out = {}
    for path in (results / "runs").glob("*/record.json"):
        record = json.loads(path.read_text())
        out[record["run_id"]] = record
    return out


def test_the_nominal_shift_reproduces_the_records_sdfs_and_a_rerun_scores_nothing_twice(
    trained, capsys
):
    """In this process (``cli.main``), one job at a time (the study's process pool is
    test_deploy's robustness test's, beside the other worker of ``make test``)."""
    from mu2e_ablate.cli import main

    results = trained
    gains_before = {p.name: p.read_bytes() for p in (results / "pid").iterdir()}
    first = ["robustness", *ROWS, f"results_dir={results}", *TINY, SHIFTS, RANGE]
    first.append("robustness.n_jobs=1")
    capsys.readouterr()
    assert main(first) == 0
    assert "4 records x 2 shifts, 0 scored before, 8 to score" in capsys.readouterr().out
    scored = entries(results)
    assert len(scored) == 8
    by_id = records(results)
    for (shift, rid), entry in scored.items():
        record = by_id[rid]
        assert entry["pid_gains"] == record["pid_gains"]  # the record's own PID, never retuned
        if shift == "nominal":
            for name in ("agent", "pid", "pidr", "noise", "ceiling"):
                assert entry[f"sdf_{name}"] == record[f"sdf_{name}"], (rid, name)
        else:  # another backend moves every controller's SDF
            assert entry["sdf_pid"] != record["sdf_pid"]
        if shift == "tracking":
            assert entry["evaluated_sim"]["backend"] == "tracking"
            assert entry["episodes"] == 2
    # Nothing was tuned on a shifted simulator: the gains files are the nominal ones, unchanged.
    assert {p.name: p.read_bytes() for p in (results / "pid").iterdir()} == gains_before

    table = (results / "tables" / "robustness.csv").read_text().splitlines()
    assert len(table) == 1 + (2 + 2) * 2  # (2 rows + PID+R + unregulated) x 2 shifts
    assert (results / "figures" / "robustness.png").stat().st_size > 10_000
    md = (results / "tables" / "robustness.md").read_text()
    assert "| row | nominal | tracking |" in md

    # the reruns
    rerun = first
    stamps = {p: p.stat().st_mtime_ns for p in (results / "robustness").glob("*/*.json")}
    assert main(rerun) == 0
    assert "8 scored before, 0 to score" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    victim = next(iter(stamps))
    victim.unlink()
    assert main(rerun) == 0
    assert "7 scored before, 1 to score" in capsys.readouterr().out
    assert victim.is_file()


def test_a_frequency_shift_moves_the_ripple_lines_and_nothing_else(sim_cfg):
    shift = load_shift("mains_plus0.5pct")
    shifted = shifted_sim(sim_cfg, shift)
    changed = {k for k, v in asdict(shifted).items() if asdict(sim_cfg)[k] != v}
    assert changed == {"ripple_hz"}
    assert shifted.ripple_hz == pytest.approx([f * 1.005 for f in sim_cfg.ripple_hz])
    episodes = heldout_episodes([3], 2)
    nominal, moved = (
        draw_disturbance(sim_cfg, episodes),
        shifted_disturbance(shifted, shift, episodes),
    )
    assert bool((nominal.monitor_noise == moved.monitor_noise).all())
    assert not bool((nominal.tune == moved.tune).all())
    # Without ripple the two simulators draw the very same spill: only the lines moved.
    quiet = {"ripple_tune": [0.0] * len(sim_cfg.ripple_hz)}
    assert bool(
        (
            draw_disturbance(replace(sim_cfg, **quiet), episodes).tune
            == draw_disturbance(replace(shifted, **quiet), episodes).tune
        ).all()
    )


def test_an_extra_line_adds_one_sinusoid_at_its_frequency_and_keeps_every_other_draw(sim_cfg):
    shift = load_shift("extra_line")
    sim = shifted_sim(sim_cfg, shift)
    episodes = heldout_episodes([0, 1], 2)
    base = draw_disturbance(sim_cfg, episodes)
    extra = shifted_disturbance(sim, shift, episodes)
    assert bool((base.monitor_noise == extra.monitor_noise).all())
    added = (extra.tune - base.tune).double().numpy()
    t_s = substep_times_ms(sim) * 1e-3
    for row in added:  # least squares on sin/cos at 90 Hz explains all of it
        basis = np.stack([np.sin(2 * np.pi * 90.0 * t_s), np.cos(2 * np.pi * 90.0 * t_s)], 1)
        coef, *_ = np.linalg.lstsq(basis, row, rcond=None)
        assert np.hypot(*coef) > 1e-5
        assert np.abs(row - basis @ coef).max() < 1e-3 * np.abs(row).max()


def test_the_tracking_shift_runs_the_tracking_backend(sim_cfg):
    shift = load_shift("tracking")
    sim = shifted_sim(sim_cfg, shift)
    assert sim.backend == "tracking" and sim.tracking_particles == 4000
    assert isinstance(make_model(sim), TrackingSpillModel)
    assert shift.episodes == 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "add: {latency_steps: -2}",
            "sim.latency_steps=-1 is invalid: accepted an integer in [0, 1000]",
        ),
        ("extra_lines: [{hz: 5000.0, tune: 1.0e-5}]", "below the control loop's Nyquist frequency"),
        ("scale: {ripple_hz: 9.0}", "below the control loop's Nyquist frequency"),
        ("set: {latency: 3}", "sim key 'latency' is unknown"),
        ("scale: {backend: 2}", "sim.backend is not numeric"),
        ("tilt: {ripple_hz: 1.0}", "unknown operations ['tilt']"),
        ("episodes: 0", "episodes=0 is invalid: accepted an integer >= 1"),
    ],
)
def test_a_shift_that_makes_the_simulator_invalid_is_refused_naming_the_key(sim_cfg, text, message):
    import yaml

    with pytest.raises(ConfigError) as err:
        shifted_sim(sim_cfg, parse_shift("mine", yaml.safe_load(text)))
    assert "shift mine" in str(err.value) and message in str(err.value)


def test_bad_input_is_one_line_exit_2_and_writes_nothing(trained, tmp_path, capsys):
    """In this process (``cli.main``): each case fails before any scoring starts."""
    from mu2e_ablate.cli import main

    results = tmp_path / "copy"
    shutil.copytree(
        trained, results, ignore=shutil.ignore_patterns("robustness", "tables", "figures")
    )
    bad_shift = tmp_path / "backwards.yaml"
    bad_shift.write_text("add: {latency_steps: -5}\n")
    rid = next(r for r, record in records(results).items() if record["algo"] == "ppo")

    def refused(where: Path, *extra: str) -> str:
        code = main(["robustness", *ROWS, f"results_dir={where}", *TINY, *extra])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1, err
        return err

    assert "shift 'nope' is unknown: accepted [" in refused(results, "robustness.shifts=[nope]")
    assert "shift backwards: sim.latency_steps=-4 is invalid" in refused(
        results, f"robustness.shifts=[{bad_shift}]"
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no run records under" in refused(empty)
    (results / "runs" / rid / "model.zip").unlink()
    assert f"run {rid}'s model file" in refused(results)
    assert not (results / "robustness").exists() and not (results / "tables").exists()
    assert sorted(p.name for p in empty.iterdir()) == []


def test_shift_files_are_listed_and_read_from_a_path(tmp_path, sim_cfg):
    mine = tmp_path / "hot_mains.yaml"
    mine.write_text("description: a stronger 60 Hz line\nscale: {ripple_tune: 2.0}\n")
    shift = load_shift(str(mine))
    assert shift.name == "hot_mains"
    assert shifted_sim(sim_cfg, shift).ripple_tune == [2 * a for a in sim_cfg.ripple_tune]
    assert shift.key != load_shift("ripple_x1.5").key
    assert Purpose.EVAL in {e.purpose for e in heldout_episodes([0], 1)}


# -- each shift does what its name says -------------------------------------------------


def _changed(sim, shifted) -> dict:
    """The keys the shift changed: {key: (nominal, shifted)}."""
    before, after = asdict(sim), asdict(shifted)
    return {k: (before[k], v) for k, v in after.items() if before[k] != v}


def _quiet(sim):
    """``sim`` without any disturbance and with a short transit: a command's first effect on
    the spill is seen at the step it acts (as in test_sim's latency test)."""
    return replace(
        sim,
        ripple_tune=[0.0] * len(sim.ripple_hz),
        noise_tune_rms=0.0,
        monitor_noise=0.0,
        transit_delay_ms=0.0,
        transit_tail_ms=0.01,
    )


def _first_response(sim) -> int:
    """The step at which a step command given at step 50 first moves the spill."""
    import torch

    from mu2e_ablate.sim import Episode, ReducedSpillModel
    from mu2e_ablate.task.closed_loop import run_closed_loop, unregulated

    model = ReducedSpillModel(sim)
    dist = draw_disturbance(sim, [Episode(0, Purpose.EVAL, 0)])

    def kick(state):
        return torch.full_like(state.error, 0.5 if state.step >= 50 else 0.0)

    base = run_closed_loop(model, dist, unregulated).delivered[0]
    kicked = run_closed_loop(model, dist, kick).delivered[0]
    return int(torch.nonzero((kicked - base).abs() > 1e-3).flatten()[0])


@pytest.mark.parametrize("name, steps", [("latency_plus1", 1), ("latency_plus2", 2)])
def test_a_latency_shift_delays_the_loop_by_exactly_its_steps(sim_cfg, name, steps):
    shift = load_shift(name)
    shifted = shifted_sim(sim_cfg, shift)
    assert _changed(sim_cfg, shifted) == {
        "latency_steps": (sim_cfg.latency_steps, sim_cfg.latency_steps + steps)
    }
    # what the spill sees: a command moves it exactly `steps` control steps later, whatever
    # the latency it starts from
    for latency in (sim_cfg.latency_steps, 3):
        quiet = replace(_quiet(sim_cfg), latency_steps=latency)
        assert shifted_sim(quiet, shift).latency_steps == latency + steps
        assert _first_response(quiet) == 50 + latency
        assert _first_response(shifted_sim(quiet, shift)) == 50 + latency + steps


@pytest.mark.parametrize(
    "name, factor", [("mains_plus0.5pct", 1.005), ("mains_minus0.5pct", 0.995)]
)
def test_a_mains_shift_moves_every_line_by_its_percent_and_nothing_else(sim_cfg, name, factor):
    shift = load_shift(name)
    shifted = shifted_sim(sim_cfg, shift)
    assert set(_changed(sim_cfg, shifted)) == {"ripple_hz"}
    assert shifted.ripple_hz == pytest.approx([f * factor for f in sim_cfg.ripple_hz], rel=1e-12)
    # one line alone, noise off: the shifted spill's tune is a sinusoid of the moved
    # frequency (least squares leaves nothing), not of the nominal one
    episodes = heldout_episodes([2], 1)
    t_s = substep_times_ms(sim_cfg) * 1e-3

    def residual(tune: np.ndarray, hz: float) -> float:
        basis = np.stack([np.sin(2 * np.pi * hz * t_s), np.cos(2 * np.pi * hz * t_s)], 1)
        coef, *_ = np.linalg.lstsq(basis, tune, rcond=None)
        return float(np.abs(tune - basis @ coef).max() / np.abs(tune).max())

    for k, hz in enumerate(sim_cfg.ripple_hz):
        one = [a if i == k else 0.0 for i, a in enumerate(sim_cfg.ripple_tune)]
        line = replace(shifted, ripple_tune=one, noise_tune_rms=0.0, dtype="float64")
        tune = shifted_disturbance(line, shift, episodes).tune[0].numpy()
        assert residual(tune, hz * factor) < 1e-9, (hz, residual(tune, hz * factor))
        assert residual(tune, hz) > 1e-3, (hz, residual(tune, hz))


def test_ripple_x1_5_scales_every_line_by_1_5_and_keeps_the_noise(sim_cfg):
    shift = load_shift("ripple_x1.5")
    shifted = shifted_sim(sim_cfg, shift)
    assert set(_changed(sim_cfg, shifted)) == {"ripple_tune"}
    assert shifted.ripple_tune == pytest.approx([1.5 * a for a in sim_cfg.ripple_tune], rel=1e-12)
    episodes = heldout_episodes([0, 5], 2)
    nominal, moved = (
        draw_disturbance(sim_cfg, episodes),
        shifted_disturbance(shifted, shift, episodes),
    )
    assert bool((nominal.monitor_noise == moved.monitor_noise).all())
    # the ripple, noise off: 1.5 times the nominal's, sample for sample
    quiet = {"noise_tune_rms": 0.0, "dtype": "float64"}
    ripple = draw_disturbance(replace(sim_cfg, **quiet), episodes).tune
    scaled = shifted_disturbance(replace(shifted, **quiet), shift, episodes).tune
    assert float(ripple.abs().max()) > 1e-4
    assert np.allclose(scaled.numpy(), 1.5 * ripple.numpy(), rtol=1e-12, atol=1e-18)


def test_monitor_noise_x2_doubles_the_monitor_noise_and_nothing_else(sim_cfg):
    shift = load_shift("monitor_noise_x2")
    shifted = shifted_sim(sim_cfg, shift)
    assert _changed(sim_cfg, shifted) == {
        "monitor_noise": (sim_cfg.monitor_noise, 2 * sim_cfg.monitor_noise)
    }
    episodes = heldout_episodes([1, 7], 2)
    nominal, moved = (
        draw_disturbance(sim_cfg, episodes),
        shifted_disturbance(shifted, shift, episodes),
    )
    assert bool((nominal.tune == moved.tune).all())
    assert float(nominal.monitor_noise.abs().max()) > 0
    assert np.allclose(moved.monitor_noise.numpy(), 2 * nominal.monitor_noise.numpy(), rtol=1e-6)


def test_the_extra_line_is_one_line_of_its_frequency_and_amplitude(sim_cfg):
    shift = load_shift("extra_line")
    ((line,),) = [shift.extra_lines]  # one line
    # as its description says: off the mains harmonics, at the 120 Hz line's median amplitude
    assert line.hz % 60.0 != 0.0
    assert line.tune == sim_cfg.ripple_tune[sim_cfg.ripple_hz.index(120.0)]
    shifted = shifted_sim(sim_cfg, shift)
    assert _changed(sim_cfg, shifted) == {}  # the preset's lines and draws are kept
    # no spread between settings or spills: the added tune is a sinusoid of exactly that
    # frequency and amplitude
    still = replace(
        shifted,
        ripple_line_sigma=0.0,
        episode_amplitude_jitter=0.0,
        episode_phase_jitter=0.0,
        dtype="float64",
    )
    episodes = heldout_episodes([0, 3], 2)
    added = (
        shifted_disturbance(still, shift, episodes).tune - draw_disturbance(still, episodes).tune
    )
    t_s = substep_times_ms(still) * 1e-3
    basis = np.stack([np.sin(2 * np.pi * line.hz * t_s), np.cos(2 * np.pi * line.hz * t_s)], 1)
    for row in added.numpy():
        coef, *_ = np.linalg.lstsq(basis, row, rcond=None)
        assert np.hypot(*coef) == pytest.approx(line.tune, rel=1e-9)
        assert np.abs(row - basis @ coef).max() < 1e-9 * line.tune


def test_the_pathological_shift_takes_its_keys_from_the_pathological_preset(sim_cfg):
    from mu2e_ablate.config.presets import load_sim_config

    shift = load_shift("pathological")
    shifted, other = shifted_sim(sim_cfg, shift), load_sim_config("pathological")
    keys = ("ripple_hz", "ripple_tune", "noise_tune_rms")
    assert shift.from_preset == ("pathological", keys)
    changed = _changed(sim_cfg, shifted)
    assert changed and set(changed) <= set(keys)
    assert all(getattr(shifted, k) == getattr(other, k) for k in keys)


def test_the_nominal_shift_changes_nothing(sim_cfg):
    shift = load_shift("nominal")
    assert shifted_sim(sim_cfg, shift) == sim_cfg
    episodes = heldout_episodes([4], 2)
    nominal = draw_disturbance(sim_cfg, episodes)
    same = shifted_disturbance(sim_cfg, shift, episodes)
    assert bool((nominal.tune == same.tune).all())
    assert bool((nominal.monitor_noise == same.monitor_noise).all())


def test_every_package_shift_has_a_test_of_what_its_name_says():
    from mu2e_ablate.config.paths import CONF_DIR

    tested = {
        "nominal",
        "latency_plus1",
        "latency_plus2",
        "mains_plus0.5pct",
        "mains_minus0.5pct",
        "ripple_x1.5",
        "monitor_noise_x2",
        "extra_line",
        "pathological",
        "tracking",  # test_the_tracking_shift_runs_the_tracking_backend
    }
    assert {p.stem for p in (CONF_DIR / "shift").glob("*.yaml")} == tested


# -- what a shift file may hold, and what it is refused for ------------------------------


def _sim_keys() -> list[str]:
    from dataclasses import fields

    from mu2e_ablate.config.schema import SimConfig

    return sorted(f.name for f in fields(SimConfig) if f.name != "name")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ([1, 2], "the file holds list: accepted a mapping of ("),
        ({"from_preset": "pathological"}, "from_preset is invalid: accepted {preset: NAME"),
        ({"from_preset": {"preset": "pathological"}}, "from_preset is invalid: accepted"),
        ({"from_preset": {"preset": "p", "keys": ["nope"]}}, "sim key 'nope' is unknown: accepted"),
        ({"set": [1]}, "set is invalid: accepted a mapping of sim keys"),
        ({"add": 2.0}, "add is invalid: accepted a mapping of sim keys"),
        ({"set": {"name": "x"}}, "sim key 'name' is unknown: accepted"),
        ({"scale": {"ripple_tune": True}}, "scale.ripple_tune=True is invalid: accepted a number"),
        ({"add": {"latency_steps": "1"}}, "add.latency_steps='1' is invalid: accepted a number"),
        ({"extra_lines": [{"hz": 90.0}]}, "extra_lines[0] is invalid: accepted {hz: Hz, tune:"),
        ({"extra_lines": [{"hz": 90.0, "tune": 1e-5}, 3]}, "extra_lines[1] is invalid"),
        ({"extra_lines": [{"hz": "90", "tune": 1e-5}]}, "extra_lines[0].hz='90' is invalid"),
        ({"extra_lines": [{"hz": 90.0, "tune": None}]}, "extra_lines[0].tune=None is invalid"),
        ({"episodes": True}, "episodes=True is invalid: accepted an integer >= 1"),
        ({"episodes": 1.5}, "episodes=1.5 is invalid: accepted an integer >= 1"),
    ],
)
def test_a_malformed_shift_is_refused_naming_the_operation(data, message):
    with pytest.raises(ConfigError) as err:
        parse_shift("mine", data)
    assert str(err.value).startswith(f"shift mine: {message}")
    if "is unknown: accepted" in message:  # the keys a shift may name, all of them
        assert str(err.value).endswith(f"accepted {_sim_keys()}")


def test_an_unknown_operation_is_refused_with_the_accepted_ones():
    from mu2e_ablate.sim.shifts import OPERATIONS

    with pytest.raises(ConfigError) as err:
        parse_shift("mine", {"tilt": 1, "set": {}, "bend": 2})
    assert (
        str(err.value)
        == f"shift mine: unknown operations ['bend', 'tilt']: accepted {list(OPERATIONS)}"
    )


def test_a_shift_file_holds_each_operation_as_given():
    from mu2e_ablate.sim.shifts import ExtraLine

    shift = parse_shift(
        "mine",
        {
            "description": "all of them",
            "from_preset": {"preset": "pathological", "keys": ["noise_tune_rms", "backend"]},
            "set": {"monitor_noise": 0.0},
            "scale": {"ripple_tune": 2},
            "add": {"latency_steps": 1},
            "extra_lines": [{"hz": 90, "tune": 1e-5}, {"hz": 250.0, "tune": 0}],
            "episodes": 1,
        },
    )
    assert shift.name == "mine" and shift.description == "all of them"
    assert shift.spec() == {
        "from_preset": ("pathological", ("noise_tune_rms", "backend")),  # any key, numeric or not
        "set": {"monitor_noise": 0.0},
        "scale": {"ripple_tune": 2.0},
        "add": {"latency_steps": 1.0},
        "extra_lines": ({"hz": 90.0, "tune": 1e-5}, {"hz": 250.0, "tune": 0.0}),
        "episodes": 1,  # the least
    }
    assert shift.extra_lines == (ExtraLine(90.0, 1e-5), ExtraLine(250.0, 0.0))
    assert isinstance(shift.extra_lines[0].hz, float)
    # an empty file, and empty operations, are the nominal shift; the description is no
    # part of its identity
    empty = parse_shift("empty", None)
    assert empty.spec() == parse_shift("x", {"set": None, "extra_lines": None}).spec()
    assert empty.spec() == load_shift("nominal").spec() and empty.description == ""
    described = parse_shift("empty", {"description": "says so"})
    assert described.key == empty.key and described.description == "says so"


def test_key_changes_on_the_integer_and_list_keys_follow_their_type(sim_cfg):
    shifted = shifted_sim(sim_cfg, parse_shift("s", {"add": {"latency_steps": 2}}))
    assert shifted.latency_steps == sim_cfg.latency_steps + 2
    assert type(shifted.latency_steps) is int
    shifted = shifted_sim(sim_cfg, parse_shift("s", {"scale": {"latency_steps": 2}}))
    assert shifted.latency_steps == 2 * sim_cfg.latency_steps
    assert type(shifted.latency_steps) is int
    with pytest.raises(ConfigError) as err:
        shifted_sim(sim_cfg, parse_shift("s", {"scale": {"latency_steps": 1.5}}))
    assert str(err.value) == (
        f"shift s: scale of sim.latency_steps: {1.5 * sim_cfg.latency_steps:g} is not an "
        "integer: accepted integer results"
    )
    shifted = shifted_sim(sim_cfg, parse_shift("s", {"add": {"ripple_hz": 1}}))
    assert shifted.ripple_hz == [f + 1.0 for f in sim_cfg.ripple_hz]
    assert all(type(f) is float for f in shifted.ripple_hz)
    shifted = shifted_sim(sim_cfg, parse_shift("s", {"set": {"monitor_noise": 0.125}}))
    assert _changed(sim_cfg, shifted) == {"monitor_noise": (sim_cfg.monitor_noise, 0.125)}


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"extra_lines": [{"hz": 0.0, "tune": 1e-5}]},
            "ripple lines [60.0, 120.0, 180.0, 360.0, 720.0, 0.0] Hz are invalid: accepted frequencies in (0, 5000) Hz",
        ),
        (
            {"extra_lines": [{"hz": -5.0, "tune": 1e-5}]},
            "ripple lines [60.0, 120.0, 180.0, 360.0, 720.0, -5.0] Hz are invalid",
        ),
        (  # the simulator's own check, named by the shift
            {"add": {"ripple_hz": -60.0}},
            "sim.ripple_hz=[0.0, 60.0, 120.0, 300.0, 660.0] is invalid: accepted frequencies in [1, 100000] [Hz]",
        ),
        (
            {"extra_lines": [{"hz": 90.0, "tune": -1e-5}]},
            "extra_lines' tune amplitudes are invalid: accepted values >= 0",
        ),
        (  # the simulator's own check of its lists
            {"set": {"ripple_hz": [90.0]}},
            "sim.ripple_tune=[0.00026, 3.5e-05, 2e-05, 1.5e-05, 5e-06] is invalid: accepted a "
            "list as long as sim.ripple_hz (1)",
        ),
    ],
)
def test_a_line_at_zero_or_a_negative_amplitude_is_refused(sim_cfg, data, message):
    with pytest.raises(ConfigError) as err:
        shifted_sim(sim_cfg, parse_shift("s", data))
    assert str(err.value).startswith(f"shift s: {message}")
    if "ripple lines" in message:
        assert str(err.value).endswith(") Hz, below the control loop's Nyquist frequency")
    if "tune amplitudes" in message:
        assert str(err.value) == f"shift s: {message}"


def test_a_zero_amplitude_line_a_line_below_1_hz_and_no_line_at_all_are_accepted(sim_cfg):
    shift = parse_shift("s", {"extra_lines": [{"hz": 90.0, "tune": 0.0}]})
    assert shifted_sim(sim_cfg, shift) == sim_cfg
    slow = parse_shift("s", {"extra_lines": [{"hz": 0.5, "tune": 1e-5}]})  # a drift
    assert shifted_sim(sim_cfg, slow) == sim_cfg
    quiet = parse_shift("s", {"set": {"ripple_hz": [], "ripple_tune": []}})
    assert shifted_sim(sim_cfg, quiet).ripple_hz == []


def test_a_shift_is_found_by_name_or_path_and_refused_in_one_line(tmp_path):
    from mu2e_ablate.config.paths import CONF_DIR
    from mu2e_ablate.sim.shifts import available_shifts

    package = sorted(p.stem for p in (CONF_DIR / "shift").glob("*.yaml"))
    assert sorted(available_shifts()) == package
    with pytest.raises(ConfigError) as err:
        load_shift("nope")
    assert (
        str(err.value) == f"shift 'nope' is unknown: accepted {available_shifts()} or a .yaml path"
    )
    missing = tmp_path / "gone.yaml"
    with pytest.raises(ConfigError) as err:
        load_shift(str(missing))
    assert str(err.value) == (
        f"shift file {missing} does not exist: accepted {available_shifts()} or a .yaml path"
    )
    broken = tmp_path / "broken.yml"  # .yml too
    broken.write_text("scale: {ripple_tune: [\n")
    with pytest.raises(ConfigError) as err:
        load_shift(str(broken))
    assert str(err.value) == f"shift broken: {broken} is unreadable (ParserError)"
    broken.write_text("scale: {ripple_tune: 3}\n")
    assert load_shift(str(broken)).scale == {"ripple_tune": 3.0}


# -- an extra line's spread between settings and spills -----------------------------------

_LINES = parse_shift(
    "two", {"extra_lines": [{"hz": 90.0, "tune": 2e-5}, {"hz": 250.0, "tune": 2e-5}]}
)


def _fitted(sim, episodes, **spread) -> np.ndarray:
    """(amplitude, phase) of each extra line in each spill, (B, 2 lines, 2), fitted by least
    squares to the tune the shift adds; ``spread``: the sim's spread keys (others 0)."""
    keys = {"ripple_line_sigma": 0.0, "episode_amplitude_jitter": 0.0, "episode_phase_jitter": 0.0}
    still = replace(sim, **{**keys, **spread}, dtype="float64")
    added = (
        shifted_disturbance(still, _LINES, episodes).tune - draw_disturbance(still, episodes).tune
    )
    t_s = substep_times_ms(still) * 1e-3
    basis = np.concatenate(
        [
            np.stack([np.sin(2 * np.pi * f * t_s), np.cos(2 * np.pi * f * t_s)], 1)
            for f in (90.0, 250.0)
        ],
        axis=1,
    )
    out = []
    for row in added.numpy():
        coef, *_ = np.linalg.lstsq(basis, row, rcond=None)
        assert np.abs(row - basis @ coef).max() < 1e-9 * np.abs(row).max()
        pairs = coef.reshape(2, 2)  # A sin(wt + phi) = A cos(phi) sin(wt) + A sin(phi) cos(wt)
        out.append(
            np.stack([np.hypot(pairs[:, 0], pairs[:, 1]), np.arctan2(pairs[:, 1], pairs[:, 0])], 1)
        )
    return np.array(out)


def test_an_extra_lines_amplitude_spreads_lognormally_between_settings(sim_cfg):
    episodes = heldout_episodes([0, 3], 2)  # settings 0, 0, 3, 3
    one, two = (
        _fitted(sim_cfg, episodes, ripple_line_sigma=0.3),
        _fitted(sim_cfg, episodes, ripple_line_sigma=0.6),
    )
    log_ratio = np.log(one[..., 0] / 2e-5)
    assert np.allclose(np.log(two[..., 0] / 2e-5), 2 * log_ratio)  # tune * exp(sigma z)
    assert np.allclose(one[..., 1], two[..., 1])  # the phase is no part of it
    assert np.allclose(one[0], one[1]) and np.allclose(one[2], one[3])  # a setting's spills
    assert not np.allclose(one[0], one[2])  # two settings
    assert not np.isclose(one[0, 0, 0], one[0, 1, 0])  # two lines: streams of their own
    assert np.abs(log_ratio).max() < 0.3 * 4  # a few sigma at most


def test_an_extra_line_jitters_from_spill_to_spill(sim_cfg):
    from mu2e_ablate.sim import Episode

    episodes = [
        Episode(0, Purpose.EVAL, 0), Episode(0, Purpose.EVAL, 1), Episode(0, Purpose.TRAIN, 0)
    ]  # fmt: skip
    still = _fitted(sim_cfg, episodes)
    amp1 = _fitted(sim_cfg, episodes, episode_amplitude_jitter=0.05)
    amp2 = _fitted(sim_cfg, episodes, episode_amplitude_jitter=0.1)
    assert np.allclose(still[..., 0], 2e-5)  # no spread: the median amplitude
    assert np.allclose(amp2[..., 0] / 2e-5 - 1, 2 * (amp1[..., 0] / 2e-5 - 1))  # 1 + j z
    assert np.allclose(amp1[..., 1], still[..., 1])
    ph1 = _fitted(sim_cfg, episodes, episode_phase_jitter=0.05)
    ph2 = _fitted(sim_cfg, episodes, episode_phase_jitter=0.1)
    assert np.allclose(ph1[..., 0], 2e-5)
    assert np.allclose(ph2[..., 1] - still[..., 1], 2 * (ph1[..., 1] - still[..., 1]))
    # each spill its own draw: another index, another purpose
    jitter = amp1[..., 0]
    assert not np.isclose(jitter[0, 0], jitter[1, 0]) and not np.isclose(jitter[0, 0], jitter[2, 0])
    assert not np.isclose(ph1[0, 0, 1], ph1[2, 0, 1])


def test_an_extra_lines_draws_are_its_own_streams(sim_cfg):
    """Keyed by (tag, setting, line) between settings and (tag, setting, purpose, index,
    line) between spills: never the preset's streams, the same spill on every call."""
    from mu2e_ablate.sim import Episode
    from mu2e_ablate.sim.shifts import _LINE_TAG

    spread = {"ripple_line_sigma": 0.3, "episode_amplitude_jitter": 0.05}
    episodes = [Episode(2, Purpose.EVAL, 1), Episode(5, Purpose.TRAIN, 0)]
    fitted = _fitted(sim_cfg, episodes, episode_phase_jitter=0.1, **spread)
    for row, ep in enumerate(episodes):
        for k in range(2):
            setting = np.random.default_rng([_LINE_TAG, ep.setting_seed, k])
            amplitude = 2e-5 * np.exp(0.3 * setting.standard_normal())
            phase = setting.uniform(0.0, 2.0 * np.pi)
            spill = np.random.default_rng(
                [_LINE_TAG, ep.setting_seed, int(ep.purpose), ep.index, k]
            )
            amplitude *= 1.0 + 0.05 * spill.standard_normal()
            phase += 0.1 * spill.standard_normal()
            assert fitted[row, k, 0] == pytest.approx(amplitude, rel=1e-6)
            turn = (fitted[row, k, 1] - phase) / (2 * np.pi)
            assert turn == pytest.approx(round(turn), abs=1e-6)  # the same phase, mod 2 pi
    # in the simulator's own precision
    tune = shifted_disturbance(sim_cfg, _LINES, episodes).tune
    assert tune.dtype == draw_disturbance(sim_cfg, episodes).tune.dtype
