"""A project's own options and sweeps, outside the package: ``./conf`` and ``./sweeps`` of
the working directory (or ``$MU2E_CONF_DIR``, ``$MU2E_SWEEPS_DIR``), searched first.

Every test runs from a directory outside the repository (``tmp_path``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from budgets import TINY_PPO

from mu2e_ablate.cli import EXIT_BAD_INPUT, EXIT_OK, help_text, main
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.paths import CONF_DIR, CONF_ENV, SWEEPS_ENV
from mu2e_ablate.config.presets import load_option, resolve_state
from mu2e_ablate.experiment.named_sweeps import named_sweep, requested_table
from mu2e_ablate.experiment.records import run_id

MY_ROW = """\
# @package _global_
# My row: the headline's actor and state, -EMA alpha=0.3
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: ppo
  - override /state: pid_act

reward:
  alpha: 0.3

row: my_row
"""

MY_STUDY = """\
description: my row against the headline
experiments: [headline, my_row]
reference: headline
"""


@pytest.fixture(autouse=True)
def _no_user_dirs_from_outside(monkeypatch):
    """The environment of the test run names no user dirs of its own."""
    monkeypatch.delenv(CONF_ENV, raising=False)
    monkeypatch.delenv(SWEEPS_ENV, raising=False)


def _project(root: Path) -> Path:
    """A project directory with its own row and sweep."""
    (root / "conf" / "experiment").mkdir(parents=True)
    (root / "conf" / "experiment" / "my_row.yaml").write_text(MY_ROW)
    (root / "sweeps").mkdir()
    (root / "sweeps" / "my_study.yaml").write_text(MY_STUDY)
    return root


@pytest.mark.slow
def test_a_users_experiment_runs_as_experiment_NAME(tmp_path, monkeypatch, pid_results):
    """``mu2e-ablate experiment=my_row`` from the project's directory: the Hydra app
    composes what ``compose_run`` validated (one run id), and the run is recorded."""
    project = _project(tmp_path / "project")
    results = tmp_path / "results"
    shutil.copytree(pid_results / "pid", results / "pid")
    monkeypatch.chdir(project)
    args = ["experiment=my_row", "seed=0", f"results_dir={results}", *TINY_PPO]
    assert main(args) == EXIT_OK
    run = compose_run(args)[1]
    assert (run.row, run.reward.alpha) == ("my_row", 0.3)
    record = json.loads((results / "runs" / run_id(run) / "record.json").read_text())
    assert record["status"] == "done" and record["config"]["row"] == "my_row"


@pytest.mark.slow
def test_a_users_sweep_runs_its_ceilings_then_its_rows_in_this_process(
    tmp_path, monkeypatch, pid_results
):
    """``sweep my_study`` with joblib's one job, which runs each job in this process: the
    ceilings' launch resets Hydra's plugins (``Singleton.set_state``), and the rows' launch
    must still find the user's row."""
    from mu2e_ablate.experiment import app

    project = _project(tmp_path / "project")
    results = tmp_path / "results"
    shutil.copytree(pid_results / "pid", results / "pid")
    monkeypatch.chdir(project)

    def done() -> dict[str, dict]:
        records = (json.loads(p.read_text()) for p in results.glob("runs/*/record.json"))
        return {r["run_id"]: r for r in records if r["status"] == "done"}

    after_each: list[dict[str, dict]] = []  # the done records after each of Hydra's launches
    real_launch = app.launch

    def launch(args, multirun, composed=False):
        code = real_launch(args, multirun, composed)
        after_each.append(done())
        return code

    monkeypatch.setattr(app, "launch", launch)
    args = ["seed=0", f"results_dir={results}", "hydra.launcher.n_jobs=1", *TINY_PPO]
    assert main(["sweep", "my_study", *args]) == EXIT_OK
    assert (results / "tables" / "my_study.csv").is_file()
    # two launches: the ceiling the two rows share (BPTT on their actor), then the rows
    assert len(after_each) == 2
    first, second = after_each
    ((ceiling_id, ceiling),) = first.items()  # the ceiling alone, before any row
    assert ceiling["config"]["row"] == "ceiling" and ceiling["algo"] == "bptt"
    rows = {r["config"]["row"]: r for rid, r in second.items() if rid != ceiling_id}
    assert set(rows) == {"headline", "my_row"} and len(second) == 3
    for row in rows.values():  # each row scored against that ceiling
        assert row["ceiling_run_id"] == ceiling_id
        assert row["sdf_ceiling"] == ceiling["sdf_agent"]
        assert row["vs_ceiling"] == pytest.approx(
            100 * (row["sdf_agent"] - ceiling["sdf_agent"]) / ceiling["sdf_agent"]
        )


def test_a_users_sweep_is_planned_and_tabled_by_name(tmp_path, monkeypatch, capsys):
    project = _project(tmp_path / "project")
    results = tmp_path / "results"
    monkeypatch.chdir(project)
    request, where = requested_table(["my_study", "seed=0,1", f"results_dir={results}"])
    assert [row.label for row in request.rows] == ["headline", "my_row"]
    assert request.reference == "headline" and where == str(results)
    # `table my_study` on no records: its one line, and nothing written
    assert main(["table", "my_study", "seed=0,1", f"results_dir={results}"]) == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "no run records" in lines[0], lines
    assert not results.exists()


def test_the_package_sweeps_and_options_still_work_beside_the_users(tmp_path, monkeypatch):
    _project(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert named_sweep("alpha")["reference"]
    assert compose_run(["experiment=headline"])[1].row == "headline"


def test_help_lists_the_users_options_after_their_directory(tmp_path, monkeypatch):
    project = _project(tmp_path)
    (project / "conf" / "state").mkdir()
    shutil.copy(CONF_DIR / "state" / "pid.yaml", project / "conf" / "state" / "pid_act.yaml")
    monkeypatch.chdir(project)
    lines = help_text().splitlines()
    assert f"             + {project}/conf/experiment: my_row" in lines, lines
    assert f"             + {project}/conf/state: pid_act (shadows the package's)" in lines
    assert f"             + {project}/sweeps: my_study" in lines
    package_experiments = next(line for line in lines if line.startswith("  experiment "))
    assert "headline" in package_experiments and "my_row" not in package_experiments
    assert any("docs/configuration.md" in line for line in lines)


def test_environment_variables_name_the_dirs(tmp_path, monkeypatch):
    project = _project(tmp_path / "elsewhere")
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    with pytest.raises(ConfigError, match="my_row is unknown"):
        compose_run(["experiment=my_row"])
    monkeypatch.setenv(CONF_ENV, str(project / "conf"))
    monkeypatch.setenv(SWEEPS_ENV, str(project / "sweeps"))
    assert compose_run(["experiment=my_row"])[1].row == "my_row"
    assert named_sweep("my_study")["experiments"] == ["headline", "my_row"]


def test_a_users_file_shadows_the_package_option_everywhere(tmp_path, monkeypatch):
    """User first, as Hydra reads the search path, and the same for the presets read
    without Hydra (the PID+R state, a ceiling's ``algo=bptt``)."""
    (tmp_path / "conf" / "state").mkdir(parents=True)
    (tmp_path / "conf" / "state" / "pid_act_res.yaml").write_text(
        "name: pid_act_res\nfeatures: [P, I, D, Res]\nresonator_hz: [60.0]\n"
    )
    (tmp_path / "conf" / "algo").mkdir()
    bptt = (CONF_DIR / "algo" / "bptt.yaml").read_text()
    assert "\nlr_reductions: 2 " in bptt
    mine = bptt.replace("\nlr_reductions: 2 ", "\nlr_reductions: 5 ")
    (tmp_path / "conf" / "algo" / "bptt.yaml").write_text(mine)
    monkeypatch.chdir(tmp_path)
    run = compose_run(["state=pid_act_res", "algo=bptt"])[1]
    assert run.state.features == ["P", "I", "D", "Res"] and run.state.resonator_hz == [60.0]
    assert resolve_state("pid_act_res") == run.state
    assert load_option("algo", "bptt") == run.algo and run.algo.lr_reductions == 5


def test_a_user_dir_that_shadows_nothing_changes_no_run_id(tmp_path, monkeypatch):
    (tmp_path / "bare").mkdir()
    monkeypatch.chdir(tmp_path / "bare")
    before = run_id(compose_run(["experiment=resonator", "seed=3"])[1])
    _project(tmp_path / "project")
    monkeypatch.chdir(tmp_path / "project")
    assert run_id(compose_run(["experiment=resonator", "seed=3"])[1]) == before


BAD_ENV = [
    ({CONF_ENV: "/no/such/conf"}, ["experiment=headline"], CONF_ENV),
    ({CONF_ENV: "/no/such/conf"}, ["-m", "seed=0"], CONF_ENV),
    ({CONF_ENV: "/no/such/conf"}, ["sweep", "alpha"], CONF_ENV),
    ({SWEEPS_ENV: "/no/such/sweeps"}, ["sweep", "alpha"], SWEEPS_ENV),
    ({SWEEPS_ENV: "/no/such/sweeps"}, ["table", "alpha"], SWEEPS_ENV),
]


@pytest.mark.parametrize("env, args, key", BAD_ENV, ids=lambda a: str(a)[:40])
def test_an_env_var_naming_no_directory_is_one_line(tmp_path, monkeypatch, capsys, env, args, key):
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "results"
    assert main([*args, f"results_dir={out}"]) == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "/no/such/" in lines[0], lines
    assert "accepted" in lines[0] and list(tmp_path.iterdir()) == []


def test_a_primary_config_in_the_users_dir_is_refused(tmp_path, monkeypatch):
    """A ``conf/config.yaml`` (another Hydra project's, most likely) would replace every
    default: refused in one line, naming the file."""
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "config.yaml").write_text("defaults: []\n")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as refused:
        compose_run([])
    message = str(refused.value)
    assert "\n" not in message and "config.yaml" in message and CONF_ENV in message


def test_an_options_defaults_list_merges_its_groups_options_and_refuses_a_bad_one(
    tmp_path, monkeypatch
):
    """``presets.option_values``, the one reader of an option's file without Hydra: a chain
    of bases merged before ``_self_`` (the user's options on the package's ``mu2e``),
    another group's choice and the schema entry adding no keys; a typo, a loop, a broken
    file and a list refused."""
    from mu2e_ablate.config.presets import load_sim_config, option_values

    sim = tmp_path / "conf" / "sim"
    sim.mkdir(parents=True)
    (sim / "base.yaml").write_text(
        "defaults:\n  - mu2e\n  - _self_\nname: base\nlatency_steps: 2\n"
    )
    (sim / "top.yaml").write_text("defaults:\n  - base\n  - _self_\nname: top\n")
    monkeypatch.chdir(tmp_path)
    values = option_values("sim", "top")
    assert values["name"] == "top" and values["latency_steps"] == 2
    assert load_sim_config("top").latency_steps == 2  # the mu2e preset's keys under both
    assert option_values("algo", "bptt")["name"] == "bptt"  # bptt_schema: no file, no keys
    experiment = option_values("experiment", "headline")  # override /policy: ... entries
    assert "defaults" not in experiment and experiment["row"] == "headline"

    (sim / "typo.yaml").write_text("defaults:\n  - mu2e_typo\n  - _self_\nname: typo\n")
    with pytest.raises(ConfigError, match="defaults entry 'mu2e_typo' names no option"):
        load_sim_config("typo")
    (sim / "loop.yaml").write_text("defaults:\n  - loop\n  - _self_\n")
    with pytest.raises(ConfigError, match=r"its defaults list loops \(loop -> loop\)"):
        option_values("sim", "loop")
    (sim / "broken.yaml").write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match=r"broken.yaml is no valid YAML \(line 2\)"):
        load_sim_config("broken")
    (sim / "listed.yaml").write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="holds a list: accepted a mapping of keys"):
        option_values("sim", "listed")


@pytest.mark.parametrize(
    "args, says",
    [
        (["a.md", "b.md"], "takes at most one argument"),
        (["seed=3"], "takes at most one argument"),
        (["--help"], "takes at most one argument"),
        (["page.txt"], "is no .md file path"),
        (["folder.md"], "is no .md file path"),
        (["nowhere/page.md"], "no directory nowhere"),
        (["notes.md"], "exists and is no configuration reference"),
    ],
)
def test_the_reference_command_refuses_a_bad_path_in_one_line_and_writes_nothing(
    tmp_path, monkeypatch, capsys, args, says
):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder.md").mkdir()
    (tmp_path / "notes.md").write_text("# My notes\n")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["reference", *args]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "notes.md").read_text() == "# My notes\n"


def test_the_reference_command_replaces_a_page_it_wrote(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["reference", "page.md"]) == EXIT_OK
    first = (tmp_path / "page.md").read_text()
    (tmp_path / "conf" / "experiment").mkdir(parents=True)
    (tmp_path / "conf" / "experiment" / "mine.yaml").write_text("# @package _global_\nrow: mine\n")
    assert main(["reference", "page.md"]) == EXIT_OK
    second = (tmp_path / "page.md").read_text()
    assert "`mine` (yours" in second and "`mine`" not in first


BROKEN_SWEEPS = [
    ("experiments: [headline\n  x: : :\n", "no valid YAML (line 2"),
    (bytes(range(128, 256)), "no UTF-8 text"),
    ("- headline\n- sum\n", "holds a list, not a mapping"),
    ("experiments: [headline]\nseeds: 0\n", "seeds: 0 is invalid: accepted a non-empty list"),
    ("experiments: [headline]\nseeds: [0, 1.5]\n", "seeds: [0, 1.5] is invalid"),
    ("experiments: [headline]\nseeds: [true]\n", "seeds: [True] is invalid"),
    ("experiments: headline\n", "experiments: 'headline' is invalid: accepted a list"),
    ("experiments: [headline]\npaper_rows: two\n", "paper_rows: 'two' is invalid"),
    ("experiments: [headline]\nreference: [a]\n", "reference: ['a'] is invalid"),
]


@pytest.mark.parametrize("command", ["sweep", "table"])
@pytest.mark.parametrize("text, message", BROKEN_SWEEPS, ids=lambda v: str(v)[:24])
def test_a_broken_sweep_file_is_one_line_naming_it_and_what_is_accepted(
    tmp_path, monkeypatch, capsys, command, text, message
):
    """Broken YAML, no text at all, or a key of the wrong type: one line naming the file,
    the key and what it accepts, exit 2, before any run (nothing written)."""
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "broken.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    results = tmp_path / "results"
    assert main([command, str(path), f"results_dir={results}"]) == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error: sweep file "), lines
    assert str(path) in lines[0] and message in lines[0] and "accepted" in lines[0], lines
    assert not results.exists() and sorted(tmp_path.iterdir()) == [path]
