"""``algo.backend``: PPO and SAC through SBX (JAX) beside stable-baselines3.

The SBX actors start as the torch ones (the same first actions from the same tuned PID, on
both actors); a tiny SBX run trains, records its backend and versions, saves and loads
through the registry; the default backend leaves every run id and record as before the key;
bad input is one line, exit 2, nothing written; the actor warm-up freezes the SBX actor.
"""

from __future__ import annotations

import json
import shutil
import textwrap
from dataclasses import replace
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
from budgets import TINY, TINY_PPO, TINY_SAC, cli, tiny_run

from mu2e_ablate.agents.algorithms import REGISTRY, algorithm, build_model, load_agent
from mu2e_ablate.agents.controller import deterministic_action
from mu2e_ablate.agents.training import make_training_env, start_training
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.controllers.gains import tuned_gains
from mu2e_ablate.experiment.records import run_id
from mu2e_ablate.experiment.run import execute, saved_config

pytest.importorskip("sbx", reason="the sbx extra (make install installs it)")

HEADLINE_SEED0_RUN_ID = "200227b3be91"
"""``experiment=headline seed=0``'s run id before ``algo.backend`` existed (commit fdc39b5)."""


def _observations(run, steps: int = 40) -> np.ndarray:
    """Observations of the run's training env after ``steps`` steps under small commands:
    every feature away from zero (the resonator taps ring up)."""
    env = make_training_env(run)
    rng = np.random.default_rng(0)
    obs = env.reset()
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-0.05, 0.05, (env.num_envs, 1)).astype(np.float32))
    return np.asarray(obs, dtype=np.float32)


@pytest.mark.parametrize(
    ("experiment", "budget"),
    [("headline", TINY_PPO), ("resonator", TINY_PPO), ("resonator_sac", TINY_SAC)],
)
def test_the_sbx_actor_starts_as_the_torch_one(tmp_path, pid_results, experiment, budget):
    """From the same tuned PID, SB3's and SBX's untrained models give the same deterministic
    actions (PPO: K . f; SAC: tanh(K . f)) on the same observations, with and without the
    resonator features, and start their noise at the same log std."""
    import torch

    run = tiny_run(tmp_path, pid_results, f"experiment={experiment}", *budget[len(TINY) :])
    gains = tuned_gains(run, show_progress=False)
    obs = _observations(run)
    actions = {}
    for backend in ("sb3", "sbx"):
        cfg = replace(run, algo=replace(run.algo, backend=backend))
        model = build_model(cfg, make_training_env(cfg), gains)
        actions[backend] = deterministic_action(model.policy, torch.as_tensor(obs)).detach().numpy()
        if backend == "sbx":
            log_std = np.asarray(model.policy.actor_state.params["params"]["log_std"])
            assert log_std.shape == (obs.shape[1], 1)  # gSDE: one std per feature
            np.testing.assert_array_equal(log_std, run.policy.log_std_init)
    assert np.abs(actions["sb3"]).max() > 1e-3  # the PID acts: a test of something
    np.testing.assert_allclose(actions["sbx"], actions["sb3"], rtol=1e-5, atol=1e-7)


def test_a_tiny_sbx_run_records_its_backend_saves_and_loads(tmp_path, pid_results):
    """An SBX run trains, names its backend and the versions of jax, flax and sbx-rl in its
    record and config, is a run of its own (its id is not the SB3 run's), and its model loads
    through the registry (as figures and robustness load it) with the same actions."""
    import torch

    from mu2e_ablate.studies.robustness import _policy

    run = tiny_run(tmp_path, pid_results, "experiment=headline", "algo.backend=sbx", *TINY_PPO)
    record = execute(run)
    assert record["status"] == "done" and record["backend"] == "sbx"
    for name, dist in (("jax", "jax"), ("flax", "flax"), ("sbx_rl", "sbx-rl")):
        assert record["versions"][name] == version(dist)
    assert record["config"]["algo"]["backend"] == "sbx"
    assert (
        record["run_id"]
        == run_id(run)
        != run_id(replace(run, algo=replace(run.algo, backend="sb3")))
    )
    assert record["timesteps"] == run.train.timesteps and record["curve_final_sdf"] > 0.3
    model_zip = tmp_path / "runs" / record["run_id"] / "model.zip"
    obs = torch.as_tensor(_observations(run, 10))
    loaded = load_agent(record, model_zip).policy
    again = _policy(str(model_zip), "ppo", record["created"], "sbx")
    trained = deterministic_action(loaded, obs).detach().numpy()
    np.testing.assert_array_equal(deterministic_action(again, obs).detach().numpy(), trained)
    # the trained actor, not the PID it started from
    fresh = build_model(run, make_training_env(run), tuned_gains(run, show_progress=False))
    assert not np.allclose(deterministic_action(fresh.policy, obs).detach().numpy(), trained)
    with pytest.raises(Exception):  # noqa: B017 (SB3 cannot read SBX's zip: the backend matters)
        load_agent({**record, "backend": "sb3"}, model_zip)


def test_the_default_backend_keeps_run_ids_and_records(tmp_path):
    """``algo.backend=sb3`` (the default) is no part of a run's id or its saved config:
    the headline's id is the one it had before the key; ``sbx`` makes another run."""
    _, run = compose_run(["experiment=headline", "seed=0", f"results_dir={tmp_path}"])
    assert run.algo.backend == "sb3"
    assert run_id(run) == HEADLINE_SEED0_RUN_ID
    assert "backend" not in saved_config(run)["algo"]
    _, sbx = compose_run(["experiment=headline", "seed=0", "algo.backend=sbx"])
    assert run_id(sbx) != HEADLINE_SEED0_RUN_ID
    assert saved_config(sbx)["algo"]["backend"] == "sbx"


@pytest.mark.parametrize(
    "experiment", ["trpo_resonator", "tqc_resonator", "ars_resonator", "bptt_headline"]
)
def test_sbx_for_an_algorithm_without_an_sbx_entry_is_refused(tmp_path, experiment):
    """TRPO and TQC have the key but no SBX entry (the registry says which have one); ARS
    and BPTT do not have the key: one line each, naming the key."""
    with pytest.raises(ConfigError, match=r"algo\.backend") as err:
        _, run = compose_run(
            [f"experiment={experiment}", "algo.backend=sbx", f"results_dir={tmp_path}"]
        )
        run_id(run)  # the identity asks the registry, before any work
    assert "\n" not in str(err.value)
    with_sbx = [name for name, entry in REGISTRY.items() if entry.sbx is not None]
    assert with_sbx == ["ppo", "sac"]
    if algorithm(experiment.split("_")[0]).schema.__dataclass_fields__.get("backend"):
        assert "sbx with algo=ppo, sac" in str(err.value)


BLOCK_SBX = textwrap.dedent(
    """
    import sys
    sys.modules["sbx"] = None  # as if the sbx extra were not installed
    """
)


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["algo.backend=nope"], "algo.backend='nope' is invalid: accepted one of: sb3, sbx"),
        (["experiment=sac", "algo.backend=sbx"], "pip install -e '.[sbx]'"),
    ],
)
def test_bad_backend_is_one_line_exit_2_nothing_written(tmp_path, args, says):
    """``algo.backend=nope``, and ``sbx`` without the extra (hidden here from the process):
    one line saying what is accepted (how to install it), exit 2, no results dir made."""
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "sitecustomize.py").write_text(BLOCK_SBX)
    results = tmp_path / "results"
    proc = cli(*args, f"results_dir={results}", env={"PYTHONPATH": str(tmp_path / "site")})
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error:") and says in lines[0]
    assert not results.exists()


def test_the_actor_warmup_freezes_the_sbx_actor(tmp_path, pid_results):
    """``train.actor_warmup``: the SBX actor's parameters stay bit for bit while the critic
    learns, then move; its Adam starts afresh when it is unfrozen."""
    run = tiny_run(
        tmp_path,
        pid_results,
        "experiment=sac",
        "algo.backend=sbx",
        *TINY_SAC[len(TINY) :],
        "train.actor_warmup=2580",
    )
    session = start_training(run, tuned_gains(run, show_progress=False))
    policy = session.model.policy

    def params(state) -> list[np.ndarray]:
        import jax

        return [np.asarray(p) for p in jax.tree_util.tree_leaves(state.params)]

    actor0, critic0 = params(policy.actor_state), params(policy.qf_state)
    session.learn(1720)  # past learning_starts (860), inside the warm-up
    assert all(np.array_equal(a, b) for a, b in zip(params(policy.actor_state), actor0))
    assert not all(np.array_equal(a, b) for a, b in zip(params(policy.qf_state), critic0))
    session.learn(1720)  # past the warm-up
    assert not all(np.array_equal(a, b) for a, b in zip(params(policy.actor_state), actor0))


def test_the_backend_sweep_pairs_each_sbx_row_with_its_sb3_twin():
    """``sweeps/backend.yaml``: the four rows with ``algo.backend=sbx``, each compared with
    the same row through SB3."""
    import yaml

    from mu2e_ablate.config.paths import SWEEPS_DIR

    sweep = yaml.safe_load((Path(SWEEPS_DIR) / "backend.yaml").read_text())
    assert sweep["experiments"] == ["headline", "resonator", "sac", "resonator_sac"]
    assert sweep["overrides"] == ["algo.backend=sbx"]
    assert sweep["seeds"] == list(range(9))


def test_records_name_no_backend_by_default(tmp_path, pid_results):
    """An SB3 run's record holds no ``backend`` key and no SBX versions (as before the key)."""
    run = tiny_run(tmp_path, pid_results, "experiment=headline", *TINY_PPO)
    record = execute(run)
    assert "backend" not in record and "jax" not in record["versions"]
    saved = json.loads((tmp_path / "runs" / record["run_id"] / "record.json").read_text())
    assert "backend" not in saved["config"]["algo"]
    shutil.rmtree(tmp_path / "runs")


def test_the_backend_table_pairs_each_row_with_its_twin_by_seed(tmp_path):
    """``report.backend``: each SBX row's paired difference is against its own SB3 twin, seed
    by seed (a twin missing a seed pairs the rest, not by position), from the records alone;
    the page's block is filled, the rest of it kept."""
    from budgets import fake_record

    from mu2e_ablate.experiment.named_sweeps import requested_table
    from mu2e_ablate.report.backend import BEGIN, END, write_backend_table

    for sweep, offset in (("backend", 1.0), ("backend_sb3", 0.0)):
        request, _ = requested_table([sweep, f"results_dir={tmp_path}"])
        for k, row in enumerate(request.rows):
            for seed, rid in zip(row.seeds, row.run_ids):
                if sweep == "backend_sb3" and k == 0 and seed == 0:
                    continue  # the headline's twin lacks seed 0
                # vs PID by row and seed; SBX is ahead of its twin by offset + k / 10 points
                fake_record(tmp_path, rid, seed, vs_pid=10.0 * k + seed + offset * (1 + k / 10))
    doc = tmp_path / "page.md"
    doc.write_text(f"intro\n{BEGIN}\nold\n{END}\noutro\n")
    frame = write_backend_table(str(tmp_path), doc)
    assert list(frame["row"]) == ["headline", "resonator", "sac", "resonator_sac"]
    assert list(frame["n_pairs"]) == [8, 9, 9, 9]
    np.testing.assert_allclose(frame["diff_sbx_vs_sb3_mean"], [1.0, 1.1, 1.2, 1.3])
    assert list(frame["p_improve_sbx_vs_sb3"]) == [1.0] * 4
    page = doc.read_text()
    assert page.startswith("intro\n") and page.endswith("outro\n") and "old" not in page
    assert "| headline | 8 |" in page and (tmp_path / "tables" / "backend_twins.csv").is_file()
