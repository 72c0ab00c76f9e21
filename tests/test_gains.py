"""The gains files of the PID and PID+R baselines (``controllers.gains``): what a tuning
writes, what a read refuses, and which file a run reads. The tunings are stood in for by
functions that return known gains, so each file's content is known beforehand."""

from __future__ import annotations

import io
from dataclasses import asdict, replace
from pathlib import Path

import pytest
import torch
import yaml

from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.presets import resolve_state
from mu2e_ablate.controllers import gains, tuning
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.controllers.pid_weights import pid_feature_weights
from mu2e_ablate.controllers.tuning import TuningResult
from mu2e_ablate.errors import GainsError
from mu2e_ablate.task.features import resonator_bank
from mu2e_ablate.util.progress import Progress
from mu2e_ablate.util.provenance import stable_hash

TUNED = PidGains(0.25, 0.0625, -0.5)


@pytest.fixture(scope="module")
def composed():
    """The run config, composed once (Hydra's composition is the slow part of a test)."""
    return compose_run(["pid.tune_iterations=3"])[1]


@pytest.fixture
def run(composed, tmp_path):
    return replace(composed, results_dir=str(tmp_path))


def named_run(composed, tmp_path, named: Path):
    """The run with ``pid.gains_file=named``."""
    return replace(
        composed, results_dir=str(tmp_path), pid=replace(composed.pid, gains_file=str(named))
    )


@pytest.fixture
def tunings(monkeypatch):
    """Stand-ins for the two gradient tunings: the calls they were given, and known results
    (the PID's ``TUNED``, PID+R's weights 0.5, 0.25, ... and bias -0.125)."""
    calls: dict[str, list] = {"pid": [], "pidr": []}

    def tune_pid(sim, start, seeds, episodes, iterations, lr, progress):
        calls["pid"].append((sim, start, tuple(seeds), episodes, iterations, lr))
        for i in range(iterations + 1):
            progress(i, 0.5 + 0.01 * i)
        return TuningResult(TUNED, 0.5, 0.5 + 0.01 * iterations, [])

    def tune_linear(sim, features, bank, start, seeds, episodes, iterations, lr, progress):
        calls["pidr"].append((features, start, tuple(seeds), episodes, iterations, lr))
        calls["pidr_sim"] = [sim, bank]
        progress(0, 0.6)
        weights = [0.5 / 2**i for i in range(len(start))]
        return weights, -0.125, 0.6, 0.7

    monkeypatch.setattr(gains, "tune_pid_gradient", tune_pid)
    monkeypatch.setattr(tuning, "tune_linear_gradient", tune_linear)
    return calls


def test_a_tuning_writes_the_gains_with_how_they_were_found(run, tunings):
    got, meta = gains.tune_and_write(run, show_progress=False)
    assert got == TUNED
    start = PidGains(run.pid.kp, run.pid.ki, run.pid.kd)
    assert tunings["pid"] == [
        (
            run.sim,
            start,
            tuple(run.eval.setting_seeds),
            run.pid.tune_episodes,
            run.pid.tune_iterations,
            run.pid.tune_lr,
        )
    ]
    path = gains.gains_path(run)
    assert path.parent == Path(run.results_dir) / "pid"
    assert path.name == f"{run.sim.name}-{gains.tuning_key(run)}.yaml"
    written = yaml.safe_load(path.read_text())
    assert written == {"gains": asdict(TUNED), **meta}
    assert list(written)[:2] == ["gains", "method"]  # in the order written, gains first
    assert meta["method"] == "gradient"
    assert meta["tuning_sdf_start"] == 0.5 and meta["tuning_sdf"] == pytest.approx(0.53)
    assert meta["setting_seeds"] == list(run.eval.setting_seeds)
    assert meta["tune_episodes"] == run.pid.tune_episodes
    assert meta["tune_iterations"] == run.pid.tune_iterations
    assert meta["start_gains"] == asdict(start) and meta["sim"] == asdict(run.sim)
    assert meta["sim_hash"] == gains.sim_hash(run.sim) == stable_hash(asdict(run.sim), 10)
    assert meta["tuning_key"] == gains.tuning_key(run)
    assert meta["versions"] == gains.versions() and "created" in meta
    # read back, for this simulator, and not tuned again
    assert gains.read_gains(path, run.sim) == (TUNED, written)
    assert gains.tuned_gains(run, show_progress=False) == TUNED
    assert len(tunings["pid"]) == 1


def test_tuned_gains_tunes_an_auto_file_once(run, tunings):
    assert gains.tuned_gains(run, show_progress=False) == TUNED
    assert gains.tuned_gains(run, show_progress=False) == TUNED
    assert len(tunings["pid"]) == 1


def test_the_tuning_key_is_what_the_pid_tuning_reads(run):
    pid = {k: v for k, v in asdict(run.pid).items() if not k.startswith("pidr_")}
    want = stable_hash(
        {
            "sim": asdict(run.sim),
            "pid": pid,
            "seeds": list(run.eval.setting_seeds),
            "code": gains.code_fingerprint(),
        },
        10,
    )
    assert gains.tuning_key(run) == want and len(want) == 10


def test_the_pidr_key_is_what_the_pidr_tuning_reads(composed, tmp_path, run):
    """The PID+R file's name: the hash of the simulator, every pid key (pidr_* among them),
    the PID it starts from (a tuned file by its key, a named file by its gains), the
    resonator state, the setting seeds and the code."""

    def want(start: object, of: object) -> str:
        key = stable_hash(
            {
                "sim": asdict(of.sim),
                "pid": asdict(of.pid),
                "start": start,
                "state": asdict(resolve_state(gains.PIDR_STATE)),
                "seeds": list(of.eval.setting_seeds),
                "code": gains.code_fingerprint(),
            },
            10,
        )
        return f"pidr-{of.sim.name}-{key}.yaml"

    path = gains.pidr_path(run)
    assert path == Path(run.results_dir) / "pid" / want(gains.tuning_key(run), run)
    named = tmp_path / "mine.yaml"
    gains.write_gains(named, TUNED, {"sim_hash": gains.sim_hash(run.sim)})
    mine = named_run(composed, tmp_path, named)
    assert gains.pidr_path(mine).name == want(asdict(TUNED), mine)


def test_a_named_gains_file_is_read_never_tuned(composed, tmp_path, tunings):
    named = tmp_path / "mine.yaml"
    run = named_run(composed, tmp_path, named)
    assert gains.gains_path(run) == named
    with pytest.raises(GainsError, match=r"mine\.yaml does not exist: run the study"):
        gains.tuned_gains(run, show_progress=False)
    gains.write_gains(named, TUNED, {"sim_hash": "0123456789"})  # another simulator's
    with pytest.raises(GainsError, match=r"mine\.yaml was tuned for another simulator"):
        gains.tuned_gains(run, show_progress=False)
    gains.write_gains(named, TUNED, {"sim_hash": gains.sim_hash(run.sim)})
    assert gains.tuned_gains(run, show_progress=False) == TUNED
    assert tunings["pid"] == []


def test_a_read_refuses_a_corrupt_file_and_another_simulators(run, tmp_path, sim_cfg):
    path = tmp_path / "g.yaml"
    corrupt = {  # the file, and the error its read met, named in the message
        "gains: {kp: 1, ki: 2}\n": "KeyError",
        "gains: [": "ParserError",
        "[1, 2]\n": "TypeError",
        "gains: {kp: x, ki: 1, kd: 1}": "ValueError",
    }
    for text, error in corrupt.items():
        path.write_text(text)
        with pytest.raises(GainsError, match=rf"g\.yaml is corrupt \({error}\); delete it"):
            gains.read_gains(path)
    other = {"name": "other_preset"}
    gains.write_gains(path, TUNED, {"sim_hash": "0123456789", "sim": other})
    assert gains.read_gains(path)[0] == TUNED  # no simulator given: not checked
    with pytest.raises(GainsError) as err:
        gains.read_gains(path, run.sim)
    message = str(err.value)
    assert "was tuned for another simulator (other_preset, hash 0123456789" in message
    assert f"this run: {run.sim.name}, hash {gains.sim_hash(run.sim)})" in message
    assert f"OVERRIDES='sim={run.sim.name}'" in message
    gains.write_gains(path, TUNED, {"sim_hash": "0123456789"})  # no sim: named unknown
    with pytest.raises(GainsError, match=r"\(an unknown simulator, hash 0123456789;"):
        gains.read_gains(path, run.sim)


def test_the_tuning_progress_shows_each_iteration_and_its_sdf():
    stream = io.StringIO()
    bar = Progress(3, "tune PID", stream=stream, interval_s=0.0)
    show = gains._show_sdf(bar)
    show(0, 0.51234)
    show(1, 0.6)
    assert bar.n == 2 and bar.postfix == {"sdf": "0.6000"}
    assert stream.getvalue().splitlines()[0].startswith("tune PID: 1/3 (33 %) sdf=0.5123")


def test_pidr_is_tuned_from_the_tuned_pid_written_and_read_back(run, tunings):
    controller = gains.tuned_pidr(run, show_progress=False)
    assert len(tunings["pid"]) == 1 and len(tunings["pidr"]) == 1
    features, start, seeds, episodes, iterations, lr = tunings["pidr"][0]
    assert seeds == tuple(run.eval.setting_seeds) and episodes == run.pid.tune_episodes
    assert (iterations, lr) == (run.pid.pidr_iterations, run.pid.pidr_lr)
    state = resolve_state(gains.PIDR_STATE)
    assert start == pid_feature_weights(TUNED, state.features, resonator_bank(state, run.sim))
    assert list(features) == list(state.features)
    sim, bank = tunings["pidr_sim"]  # on the run's simulator, with the state's resonators
    assert sim == run.sim and bank == resonator_bank(state, run.sim)
    weights = [0.5 / 2**i for i in range(len(start))]
    assert controller.weights.tolist() == weights and float(controller.bias) == -0.125
    assert controller.resonators == bank  # its Res features are the state's resonators
    path = gains.pidr_path(run)
    assert path.parent == gains.gains_path(run).parent
    assert path.name.startswith(f"pidr-{run.sim.name}-") and path.suffix == ".yaml"
    written = yaml.safe_load(path.read_text())
    assert list(written)[:3] == ["weights", "bias", "method"]
    assert written["weights"] == weights and written["bias"] == -0.125
    assert written["tuning_sdf_start"] == 0.6 and written["tuning_sdf"] == 0.7
    assert written["pid_gains"] == asdict(TUNED) and written["method"] == "gradient"
    assert written["sim_hash"] == gains.sim_hash(run.sim)
    assert written["state"]["features"] == list(features)
    # read, not tuned again; the same controller
    again = gains.tuned_pidr(run, show_progress=False)
    assert len(tunings["pidr"]) == 1
    assert (
        torch.equal(again.weights, controller.weights)
        and again.feature_names == controller.feature_names
        and again.resonators == bank
    )
    path.write_text("weights: [1, x\n")
    with pytest.raises(
        GainsError, match=r"PID\+R weights file .* is corrupt \(ParserError\); delete"
    ):
        gains.tuned_pidr(run, show_progress=False)


def test_pidr_of_a_named_gains_file_is_keyed_by_the_gains_in_it(composed, tmp_path, tunings):
    named = tmp_path / "mine.yaml"
    run = named_run(composed, tmp_path, named)
    gains.write_gains(named, TUNED, {"sim_hash": gains.sim_hash(run.sim)})
    first = gains.pidr_path(run)
    gains.write_gains(named, PidGains(0.3, 0.0625, -0.5), {"sim_hash": gains.sim_hash(run.sim)})
    assert gains.pidr_path(run) != first  # other gains in the file: another PID+R
    assert first.parent == tmp_path / "pid"
    # a named file tuned for another simulator is refused, not hashed into a key
    gains.write_gains(named, TUNED, {"sim_hash": "0123456789"})
    with pytest.raises(GainsError, match=r"mine\.yaml was tuned for another simulator"):
        gains.pidr_path(run)


def test_a_tuning_shows_its_progress_unless_told_not_to(run, tunings, capsys):
    assert gains.tuned_gains(run, show_progress=False) == TUNED
    assert capsys.readouterr().err == ""
    gains.gains_path(run).unlink()
    assert gains.tuned_gains(run) == TUNED  # shown by default: a line at the end in a log
    done = run.pid.tune_iterations + 1  # the start and each iteration: one unit each
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("tune PID:")]
    # the total from the start (a short one would grow only as the count passes it)
    assert lines[0].startswith(f"tune PID: 1/{done} ") and f"{done}/{done} (100 %)" in lines[-1]
    gains.gains_path(run).unlink()
    gains.tune_and_write(run)  # its own default too
    assert f"tune PID: {done}/{done} (100 %)" in capsys.readouterr().err


def test_pidr_shows_both_tunings_progress_unless_told_not_to(run, tunings, capsys):
    gains.tuned_pidr(run, show_progress=False)
    assert capsys.readouterr().err == ""
    gains.gains_path(run).unlink()
    gains.pidr_path(run).unlink()
    gains.tuned_pidr(run)  # shown by default, the PID's tuning and then PID+R's
    shown = capsys.readouterr().err
    assert "tune PID: " in shown
    assert f"tune PID+R: 1/{run.pid.pidr_iterations + 1} " in shown  # one unit an iteration
