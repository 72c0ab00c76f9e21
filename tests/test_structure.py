"""Resonator features, BPTT, PID+R, one schema per option, the env contract, no stray logs."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from budgets import TINY
from scipy.signal import lfilter
from stable_baselines3 import PPO

from mu2e_ablate.agents.algorithms import build_model
from mu2e_ablate.agents.controller import PolicyController
from mu2e_ablate.agents.training import make_training_env
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.controllers.gains import gains_path, read_gains, tuned_gains, write_gains
from mu2e_ablate.controllers.pid import PidController
from mu2e_ablate.errors import GainsError
from mu2e_ablate.experiment.records import run_id
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.evaluate import heldout_sdfs


def test_resonator_feature_follows_its_recurrence():
    bank = feat.ResonatorBank((60.0, 720.0), 0.995, 0.1)
    rng = np.random.default_rng(0)
    rates = 1.0 + 0.1 * rng.standard_normal((3, 200))
    state = feat.initial_features(3, torch.float64, resonators=bank)
    taps = []
    for t in range(200):
        state = feat.observe(state, torch.tensor(rates[:, t]), fill_bins=5)
        taps.append(feat.feature_vector(state, ["Res"]).numpy())
    taps = np.stack(taps, axis=1)  # (B, T, 2K)
    errors = rates - 1.0
    errors[:, :5] = 0.0  # fill-up: no error
    for k, hz in enumerate(bank.hz):
        w = 2 * math.pi * hz * 0.1e-3
        want = lfilter([1.0], [1.0, -2 * 0.995 * math.cos(w), 0.995**2], errors, axis=1)
        divisor = bank.divisors()[k]
        assert np.allclose(taps[:, :, 2 * k] * divisor, want, rtol=1e-9, atol=1e-12)
        assert np.allclose(taps[:, 1:, 2 * k + 1] * divisor, want[:, :-1], rtol=1e-9, atol=1e-12)


def test_pid_init_with_resonators_is_exactly_the_pid(tmp_path):
    _, run = compose_run([f"results_dir={tmp_path}", "state=pid_act_res", *TINY])
    gains = tuned_gains(run, show_progress=False)
    model = build_model(run, make_training_env(run), gains)
    agent = PolicyController(
        model.policy, run.state.features, feat.resonator_bank(run.state, run.sim)
    )
    scores = heldout_sdfs(run.sim, [3], 4, {"agent": agent, "pid": PidController(gains)})
    assert np.allclose(scores["agent"], scores["pid"], atol=1e-6)


def test_bptt_improves_on_its_start_and_loads_with_ppo_load(tmp_path):
    from mu2e_ablate.experiment.run import execute

    overrides = [
        f"results_dir={tmp_path}",
        "experiment=bptt_resonator",
        "seed=0",
        *TINY,
        "train.bptt_steps=6",
        "train.bptt_spills=16",
        "algo.curve_every=2",
    ]
    record = execute(compose_run(overrides)[1])
    assert record["sdf_agent"] > record["sdf_pid"]  # it starts at the PID
    # A BPTT run is its own ceiling: it names itself, and its headroom is what it gained.
    assert record["ceiling_run_id"] == record["run_id"] and record["algo"] == "bptt"
    assert record["headroom"] == pytest.approx(record["sdf_agent"] - record["sdf_pid"], abs=1e-12)
    directory = tmp_path / "runs" / record["run_id"]
    curve = np.loadtxt(directory / "curve.csv", delimiter=",", skiprows=1)
    assert curve.shape[0] >= 3 and curve[:, 1].max() > curve[0, 1]
    loaded = PPO.load(directory / "model.zip", device="cpu")
    assert loaded.policy.action_net.in_features == 4 + 10


def test_bptt_of_the_mlp_climbs_and_its_curve_is_the_torch_loops_score(tmp_path):
    """The MLP's ascent (the compiled reverse-mode loop): its kept actor beats its random
    start on the curve spills, and each curve point is what the torch loop scores."""
    from mu2e_ablate.agents.bptt import train_bptt
    from mu2e_ablate.agents.training import LearningCurve
    from mu2e_ablate.experiment.ceilings import ceiling_config

    run = ceiling_config(
        compose_run(
            [f"results_dir={tmp_path}", "experiment=nn", "seed=0", *TINY, "train.bptt_steps=8"]
        )[1]
    )
    run = dataclasses.replace(run, algo=dataclasses.replace(run.algo, curve_every=4))
    result = train_bptt(run, None)
    curve = [value for _, value in result.curve]
    assert len(curve) == 3 and max(curve) > curve[0]
    torch_score = LearningCurve(run, every=1).score(result.model.policy)  # the torch loop
    assert torch_score == pytest.approx(max(curve), rel=1e-5)


def test_rl_record_carries_pidr_and_its_ceiling(tmp_path):
    from mu2e_ablate.experiment.records import read_record
    from mu2e_ablate.experiment.run import execute

    record = execute(
        compose_run([f"results_dir={tmp_path}", "experiment=headline", "seed=1", *TINY])[1]
    )
    for key in ("sdf_pidr", "vs_pidr", "vs_ceiling", "provenance"):
        assert key in record
    assert {"host", "started", "finished", "cpu", "environment"} <= set(record["provenance"])
    # The ceiling is another run's record: the BPTT run of the same actor, state, sim and seed.
    assert record["ceiling_run_id"] != record["run_id"]
    ceiling = read_record(tmp_path / "runs" / record["ceiling_run_id"] / "record.json")
    assert ceiling["status"] == "done" and ceiling["algo"] == "bptt"
    for key in ("policy", "state", "features", "sim", "seed"):
        assert ceiling[key] == record[key], key
    assert ceiling["sdf_pid"] == record["sdf_pid"]  # scored on the same spills, same PID
    # ... and the one a BPTT run of that config composed afresh trains (it is skipped: done).
    again = execute(
        compose_run([f"results_dir={tmp_path}", "experiment=bptt_headline", "seed=1", *TINY])[1]
    )
    assert again.get("skipped") and again["run_id"] == ceiling["run_id"]
    agent, pid, top = record["sdf_agent"], record["sdf_pid"], ceiling["sdf_agent"]
    assert record["sdf_ceiling"] == top
    assert record["headroom"] == pytest.approx(top - pid, abs=1e-12)
    assert record["vs_ceiling"] == pytest.approx(100 * (agent - top) / top)
    if top > pid:
        assert record["headroom_captured"] == pytest.approx((agent - pid) / (top - pid))
    else:  # no headroom: no share of it
        assert record["headroom_captured"] is None


BAD = [
    (["state=pid_act_res", "state.resonator_hz=[]"], "state.resonator_hz"),
    (["state=pid_act_res", "state.resonator_hz=[60,-5]"], "state.resonator_hz"),
    (["state=pid_act_res", "state.resonator_hz=[60,5000]"], "state.resonator_hz"),
    (["state.resonator_pole=1.0"], "state.resonator_pole"),
    (["state.resonator_pole=0"], "state.resonator_pole"),
    (["algo=bptt", "sim.backend=tracking"], "sim.backend"),
    (["algo=bptt", "train.bptt_steps=0"], "train.bptt_steps"),
    (["algo=bptt", "algo.learning_rate=-1"], "algo.learning_rate"),
    (["algo=bptt", "algo.warmup=-1"], "algo.warmup"),
    (["algo=bptt", "algo.mlp_learning_rate=0"], "algo.mlp_learning_rate"),
    (["reward=sum", "reward.alpha=0.3"], "reward.alpha"),
    (["algo.tau=0.1"], "algo.tau"),
    # A renamed key names its new name: BPTT's budget moved to train.bptt_*.
    (["algo=bptt", "algo.iterations=10"], "it is now train.bptt_steps"),
    (["algo=bptt", "algo.spills=10"], "it is now train.bptt_spills"),
]


@pytest.mark.parametrize("args, key", BAD)
def test_bad_input_is_one_line_and_names_the_key(args, key):
    with pytest.raises(ConfigError) as err:
        compose_run(args)
    message = str(err.value)
    assert key in message and "accepted" in message and "\n" not in message


def test_identity_hashes_only_what_the_run_reads():
    sum_id = run_id(compose_run(["reward=sum"])[1])
    assert run_id(compose_run(["reward=sum", "train.progress_bar=false"])[1]) == sum_id
    assert "alpha" not in compose_run(["reward=sum"])[1].reward.__dict__
    # BPTT reads no reward: the ceilings of the headline and the sum row are one run
    assert run_id(compose_run(["experiment=headline", "algo=bptt"])[1]) == run_id(
        compose_run(["experiment=sum", "algo=bptt"])[1]
    )


def test_gains_tuned_for_another_simulator_are_refused(tmp_path):
    _, mu2e = compose_run([f"results_dir={tmp_path}", *TINY])
    tuned_gains(mu2e, show_progress=False)
    gains, meta = read_gains(gains_path(mu2e))
    optuna_file = tmp_path / "tune" / "pid" / "best.yaml"
    write_gains(optuna_file, gains, meta)  # a study of the mu2e preset
    _, run = compose_run([f"results_dir={tmp_path}", "sim=pathological", "pid=optuna", *TINY])
    with pytest.raises(GainsError, match="another simulator"):
        tuned_gains(run)


def test_env_method_reaches_the_batch_once_and_set_attr_honours_indices():
    vec = make_training_env(compose_run(["train.spills=4"])[1])
    calls = []
    vec.count_call = lambda: calls.append(1) or len(calls)  # type: ignore[attr-defined]
    assert vec.env_method("count_call", indices=[0, 2]) == [1, 1] and len(calls) == 1
    vec.set_attr("tag", "x", indices=[1])
    assert vec.get_attr("tag", indices=[1]) == ["x"]
    with pytest.raises(AttributeError):
        vec.get_attr("tag", indices=[0])


def test_env_runs_a_longer_spill_than_430_steps():
    import gymnasium as gym

    env = gym.make("Mu2eSpill-v0", sim_overrides={"n_steps": 500})
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, _, _, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        steps += 1
    assert steps == 500


def test_a_run_writes_no_log_file_into_the_working_directory(
    tmp_path, monkeypatch, capsys, pid_results
):
    """In this process (``cli.main``, as the console script calls it), from another working
    directory, on tuned PID gains: what Hydra writes goes under results_dir, if anywhere."""
    import shutil

    from mu2e_ablate.cli import main

    work = tmp_path / "cwd"
    work.mkdir()
    shutil.copytree(pid_results / "pid", tmp_path / "r" / "pid")
    monkeypatch.chdir(work)
    args = ["run", "experiment=bptt_headline", f"results_dir={tmp_path / 'r'}", *TINY]
    code = main([*args, "train.bptt_steps=1", "train.bptt_spills=2"])
    assert code == 0, capsys.readouterr().err[-2000:]
    assert list(work.iterdir()) == []


def test_help_lists_commands_and_groups():
    proc = subprocess.run(
        [sys.executable, "-m", "mu2e_ablate", "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0
    for word in (
        "run",
        "sweep",
        "optuna",
        "validate",
        "bench",
        "algo",
        "bptt",
        "pid_act_res",
        "exit codes",
    ):
        assert word in proc.stdout


def test_baseline_band_shares_reproduce_the_calibration():
    from mu2e_ablate.report.baseline import band_shares

    normal = band_shares(compose_run(["eval.episodes=8"])[1])
    bad = band_shares(compose_run(["eval.episodes=8", "sim=pathological"])[1])
    assert abs(normal["variance_share"].sum() - 1.0) < 1e-9
    # the reference spills: normal 0.66 below 100 Hz, pathological 0.21 (shared/data README)
    assert abs(normal["variance_share"].iloc[0] - 0.66) < 0.05
    assert abs(bad["variance_share"].iloc[0] - 0.21) < 0.05
