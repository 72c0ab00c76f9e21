"""Adding an algorithm is one registry entry, its schema class and one YAML: a toy algorithm
(SB3's A2C, which the project does not ship) added in a temporary conf dir and registry, with
no other change, is found everywhere an algorithm is: ``--help``, ``mu2e-ablate reference``,
a tiny run (trained, recorded, loaded), the structure x optimiser figure and Optuna's
refusal list."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import optuna
import pandas as pd
import pytest
from budgets import TINY, tiny_run
from stable_baselines3 import A2C
from stable_baselines3.common.policies import ActorCriticPolicy

from mu2e_ablate.agents.algorithms import (
    ON_POLICY_MLP,
    REGISTRY,
    Algorithm,
    algorithm,
    load_agent,
    sb3_builder,
)
from mu2e_ablate.agents.policies import NeuralizedPid, linear_actor
from mu2e_ablate.cli import main
from mu2e_ablate.config.bounds import (
    AtLeast,
    Between,
    FiniteAbove,
    bounds,
    check_bounds,
    discriminator,
)
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.paths import CONF_ENV
from mu2e_ablate.config.schema import ALGO_OPTIONS, GROUP_OPTIONS, algo_option
from mu2e_ablate.errors import StudyError
from mu2e_ablate.experiment.record_sets import Records
from mu2e_ablate.experiment.records import record_file
from mu2e_ablate.experiment.run import execute
from mu2e_ablate.report import figures
from mu2e_ablate.studies.optuna import agent_overrides, agent_search_space


@dataclass
class ToyConfig:
    """A2C from stable-baselines3: the toy algorithm of this test."""

    name: str = discriminator("toy")
    """Discriminator of the algo group."""
    learning_rate: float = field(default=1e-4, metadata=bounds(FiniteAbove(0)))
    """The toy's RMSprop learning rate."""
    gamma: float = field(default=0.99, metadata=bounds(Between(0, 1, "(]")))
    """The toy's discount factor."""
    n_steps: int = field(default=430, metadata=bounds(AtLeast(1)))
    """The toy's steps per env per rollout."""
    ent_coef: float = field(default=0.0, metadata=bounds(AtLeast(0, what="a value")))
    """The toy's entropy coefficient."""

    def __post_init__(self) -> None:
        check_bounds(self, "algo")


TOY_YAML = """\
# The toy algorithm: A2C
defaults:
  - toy_schema
  - _self_
name: toy
learning_rate: 3.0e-4
gamma: 0.9
n_steps: 430
"""

TOY_ROW = """\
# @package _global_
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: toy
  - override /state: pid_act
row: toy_row
"""


def _toy_space(trial: optuna.Trial, run) -> list[str]:
    return [f"algo.ent_coef={trial.suggest_float('ent_coef', 1e-8, 1e-2, log=True)}"]


@pytest.fixture
def toy(tmp_path, monkeypatch) -> Path:
    """The toy added as a project adds an algorithm: its schema (``algo_option``), its
    registry entry and ``conf/algo/toy.yaml`` (plus a row using it), in a temporary conf dir
    and registry; removed again after the test. Returns the conf dir."""
    conf = tmp_path / "project" / "conf"
    (conf / "algo").mkdir(parents=True)
    (conf / "experiment").mkdir()
    (conf / "algo" / "toy.yaml").write_text(TOY_YAML)
    (conf / "experiment" / "toy_row.yaml").write_text(TOY_ROW)
    monkeypatch.setenv(CONF_ENV, str(conf))
    monkeypatch.chdir(tmp_path)
    actor = REGISTRY["ppo"].actor_parameters  # the same actor-critic policy
    entry = Algorithm(
        ToyConfig,
        A2C,
        sb3_builder(A2C, ActorCriticPolicy, "vf", mlp_kwargs=ON_POLICY_MLP),
        actor,
        _toy_space,
    )
    monkeypatch.setitem(REGISTRY, entry.name, entry)
    algo_option(ToyConfig)
    yield conf
    del ALGO_OPTIONS["toy"]


def test_the_toy_is_an_option_of_help_and_of_the_reference(toy, tmp_path, capsys):
    assert GROUP_OPTIONS["algo"][1]["toy"] is ToyConfig
    assert main(["--help"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert f"             + {toy}/algo: toy" in lines, lines
    page = tmp_path / "reference.md"
    assert main(["reference", str(page)]) == 0
    text = page.read_text()
    section = text.split("### algo=toy: `ToyConfig`", 1)[1].split("\n### ", 1)[0]
    # the toy's own keys, their values from its YAML and their docs from its schema
    assert "| `algo.n_steps` | `int` | `430` |" in section
    assert "| `algo.learning_rate` | `float` | `0.0003` (schema: `0.0001`) |" in section
    assert "The toy's entropy coefficient." in section


def test_the_toy_composes_and_refuses_a_key_it_does_not_read(toy):
    _, run = compose_run(["algo=toy", *TINY])
    assert isinstance(run.algo, ToyConfig) and run.algo.gamma == 0.9
    assert algorithm("toy").library is A2C
    with pytest.raises(Exception, match="algo.tau"):
        compose_run(["algo=toy", "algo.tau=0.1"])


def test_optuna_tunes_the_toy_and_names_it_among_the_searchable(toy):
    _, run = compose_run(["algo=toy", *TINY])
    overrides = agent_overrides(optuna.trial.FixedTrial({"ent_coef": 1e-3}), run)
    assert overrides == ["algo.ent_coef=0.001"]
    _, bptt = compose_run(["algo=bptt", *TINY])
    with pytest.raises(StudyError, match=r"accepted an algo with a search space \(.*toy\)"):
        agent_search_space(bptt)


def _record(algo: str, row: str, seed: int, sdf: float) -> dict:
    return {
        "run_id": f"{row}-{seed}",
        "seed": seed,
        "policy": "pid",
        "state": "pid_act",
        "algo": algo,
        "reward": "ema",
        "alpha": 0.5,
        "config": {"policy": {"init": "pid"}},
        "sdf_agent": sdf,
        "sdf_pid": 0.8,
        "sdf_pidr": 0.85,
    }


def test_the_toy_has_its_cell_in_the_structure_by_optimiser_figure(toy, tmp_path, monkeypatch):
    rows = {"headline": "ppo", "toy_row": "toy"}
    recs = [
        _record(algo, row, seed, 0.8 + seed / 100) for row, algo in rows.items() for seed in (0, 1)
    ]
    records = Records({r["run_id"]: r for r in recs}, {}, [])
    frame = pd.DataFrame({"row": list(rows), "run_ids": [f"{r}-0 {r}-1" for r in rows]})
    cells = figures.structure_cells(frame, records)["PID actor\n(P, I, D, Act)"]
    assert [(c.label, c.row) for c in cells] == [("PPO", "headline"), ("TOY", "toy_row")]
    drawn = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: drawn.append(fig) or [path])
    assert figures.structure_by_optimiser(frame, records, tmp_path / "so") == [tmp_path / "so"]
    ticks = [t.get_text() for t in drawn[0].axes[0].get_xticklabels()]
    assert ticks == ["tuned PID", "PPO", "TOY"]


@pytest.mark.slow
def test_a_tiny_toy_run_trains_records_and_loads(toy, tmp_path, pid_results):
    run = tiny_run(tmp_path, pid_results, "experiment=toy_row", "seed=0")
    assert isinstance(run.algo, ToyConfig)
    record = execute(run)
    assert record["status"] == "done" and record["algo"] == "toy"
    assert record["timesteps"] >= run.train.timesteps
    model = load_agent(record, record_file(tmp_path, record, "model.zip"))
    assert isinstance(model, A2C) and isinstance(model.policy, NeuralizedPid)
    assert linear_actor(model.policy) is not None  # the neuralized PID, as PPO's
    assert record["config"]["algo"] == {
        "name": "toy",
        "learning_rate": 3e-4,
        "gamma": 0.9,
        "n_steps": 430,
        "ent_coef": 0.0,
    }


def test_the_figure_finds_the_shipped_rows_cells_in_registry_order():
    """The shipped rows' cells, as the figure used to list them by hand, and ``tqc_resonator``
    among them; rows of another reward or state (ema01, sum, no_act) fill none."""
    rows = {  # row -> (algo, reward, alpha, state, init)
        "headline": ("ppo", "ema", 0.5, "pid_act", "pid"),
        "ema01": ("ppo", "ema", 0.1, "pid_act", "pid"),
        "sum": ("ppo", "sum", None, "pid_act", "pid"),
        "no_act": ("ppo", "ema", 0.5, "pid", "pid"),
        "sac": ("sac", "ema", 0.5, "pid_act", "pid"),
        "ars_headline": ("ars", "sdf", None, "pid_act", "pid"),
        "bptt_headline": ("bptt", None, None, "pid_act", "pid"),
        "resonator": ("ppo", "ema", 0.5, "pid_act_res", "pid"),
        "ppo_resonator_sdf": ("ppo", "sdf", None, "pid_act_res", "pid"),
        "trpo_resonator": ("trpo", "ema", 0.5, "pid_act_res", "pid"),
        "resonator_sac": ("sac", "ema", 0.5, "pid_act_res", "pid"),
        "tqc_resonator": ("tqc", "ema", 0.5, "pid_act_res", "pid"),
        "ars_resonator": ("ars", "sdf", None, "pid_act_res", "pid"),
        "ars_resonator_zero": ("ars", "sdf", None, "pid_act_res", "zero"),
        "bptt_resonator": ("bptt", None, None, "pid_act_res", "pid"),
    }
    records = {}
    for row, (algo, reward, alpha, state, init) in rows.items():
        record = _record(algo, row, 0, 0.8)
        record.update(reward=reward, alpha=alpha, state=state, config={"policy": {"init": init}})
        records[record["run_id"]] = record
    frame = pd.DataFrame({"row": list(rows), "run_ids": [f"{r}-0" for r in rows]})
    cells = figures.structure_cells(frame, Records(records, {}, []))
    found = {s: [(c.label, c.row, c.variant) for c in cells[s]] for s in cells}
    assert found == {
        "PID actor\n(P, I, D, Act)": [
            ("PPO", "headline", False),
            ("SAC", "sac", False),
            ("ARS-SDF", "ars_headline", False),
            ("BPTT", "bptt_headline", False),
        ],
        "PID+R actor\n(+ resonators)": [
            ("PPO", "resonator", False),
            ("PPO-SDF", "ppo_resonator_sdf", True),
            ("TRPO", "trpo_resonator", False),
            ("SAC", "resonator_sac", False),
            ("TQC", "tqc_resonator", False),
            ("ARS-SDF", "ars_resonator", False),
            ("ARS-SDF-0", "ars_resonator_zero", True),
            ("BPTT", "bptt_resonator", False),
        ],
    }
