"""Bad input: one line naming the key and what is accepted, exit 2, nothing written."""

from __future__ import annotations

import subprocess
import sys

import pytest
from budgets import HUNG_S

BAD = [
    (["foo=1"], "foo"),
    (["state=foo"], "state"),
    (["sim=nope"], "sim"),
    (["sim.latency_steps=-1"], "sim.latency_steps"),
    (["reward.alpha=1.5"], "reward.alpha"),
    (["train.spills=0"], "train.spills"),
    (["seed=abc"], "seed"),
    (["algo=ppo2"], "algo"),
    (["policy.init=bar"], "policy.init"),
    (["experiment=foo"], "experiment"),
    (["train.timesteps=0"], "train.timesteps"),
    (["train.timesteps=1.5"], "train.timesteps"),
    (["train.timesteps=1e-3"], "train.timesteps"),
    (["seed=4294967296"], "seed"),
    (["hydra.run.dir=/proc/x"], "hydra.run.dir"),
    (["results_dir="], "results_dir"),
    (["validate", "validate.setting_seed=-1"], "validate.setting_seed"),
    (["validate", "validate.particles=100000000000000000000"], "validate.particles"),
    (["-m", "hydra/launcher=nope"], "hydra/launcher"),
    (["-m", "hydra.launcher.n_jobs=abc"], "hydra.launcher.n_jobs"),
    (["-m", "hydra.launcher.n_jobs=0"], "hydra.launcher.n_jobs"),
    (["-m", "reward.alpha=interval(0,1)"], "reward.alpha"),
    (["-m", "seed=range(0,0)"], "seed"),
    (["optuna", "tune.storage=postgresql://nobody@127.0.0.1:1/db"], "tune.storage"),
    (["foo.bar=1"], "foo.bar"),
]


IN_A_PROCESS = {"foo", "hydra.run.dir", "validate.setting_seed", "hydra/launcher", "tune.storage"}
"""Keys of the ``BAD`` cases that also run as a real process (``python -m mu2e_ablate``):
one for each command path (a run, ``validate``, ``-m``, ``optuna``) and Hydra's own output
dir. What only a process shows (its exit status, whatever the imports print on stderr)
depends on the command path, not on the bad key. Every case runs in this process too
(``test_bad_override_in_process_...``), without a process's seconds of imports."""


@pytest.mark.parametrize("args, key", [case for case in BAD if case[1] in IN_A_PROCESS])
def test_bad_override_is_one_line_exit_2_and_writes_nothing(tmp_path, args, key):
    out = tmp_path / "results"
    lead = 1 if "=" not in args[0] else 0
    proc = subprocess.run(
        # results_dir before the case's own overrides (after its command or -m), so a bad
        # results_dir= among them wins
        [sys.executable, "-m", "mu2e_ablate", *args[:lead], f"results_dir={out}", *args[lead:]],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=HUNG_S,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "accepted" in lines[0], proc.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, key", BAD)
def test_bad_override_in_process_is_one_line_exit_2_and_writes_nothing(
    tmp_path, monkeypatch, capsys, args, key
):
    """Every ``BAD`` case through ``main``, as the console script calls it."""
    from mu2e_ablate.cli import main

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "results"
    lead = 1 if "=" not in args[0] else 0
    code = main([*args[:lead], f"results_dir={out}", *args[lead:]])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "accepted" in lines[0], err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_bad_override_of_a_subcommand(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mu2e_ablate",
            "baseline",
            "reward.alpha=-0.1",
            f"results_dir={tmp_path}/r",
        ],
        capture_output=True,
        text=True,
        timeout=HUNG_S,
    )
    assert proc.returncode == 2 and "reward.alpha" in proc.stderr
    assert not (tmp_path / "r").exists()


def test_unknown_subcommand(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mu2e_ablate", "tabel"],
        capture_output=True,
        text=True,
        timeout=HUNG_S,
    )
    assert proc.returncode == 2 and "tabel" in proc.stderr and "accepted" in proc.stderr


LONG = "a" * 10_000

BAD_IN_PROCESS = [
    # a value Hydra's grammar refuses even quoted by us (it holds a comma): the quoting shown
    (["results_dir=é,b"], "results_dir", "'results_dir=\"é,b\"'"),
    (["results_dir=[é"], "results_dir", "'results_dir=\"[é\"'"),
    # 10,000 characters, of several keys and of a key
    ([f"results_dir={LONG}"], "results_dir", "at most 4096"),
    ([f"row={LONG}"], "row", "at most 4096"),
    ([f"seed={LONG}"], "seed", "at most 4096"),
    ([f"experiment={LONG}"], "experiment", "at most 4096"),
    (["table", f"results_dir={LONG}"], "results_dir", "at most 4096"),
    ([f"{LONG}=1"], "aaaa", "at most 4096"),
    # names no file can have, though shorter than the cap
    ([f"results_dir={'a' * 300}"], "results_dir", "255 bytes"),
    ([f"results_dir=x/{'é' * 200}"], "results_dir", "255 bytes"),
    ([f"pid.gains_file={'a' * 300}.yaml"], "pid.gains_file", "255 bytes"),
    ([f"hydra.run.dir={'a' * 300}"], "hydra.run.dir", "255 bytes"),
    ([f"experiment={'a' * 300}"], "experiment", "accepted experiment={"),
    ([f"{'a' * 300}=1"], "unknown config key", "accepted keys at the top level"),
    ([f"sim.{'a' * 300}=1"], "unknown config key", "accepted keys under 'sim'"),
    (["optuna", f"tune.study_name={'a' * 600}"], "tune.study_name", "512"),
    # output dirs Hydra would fail to create after the checks
    (["hydra.run.dir=/proc/x"], "hydra.run.dir", "writable directory"),
    (["-m", "seed=0", "hydra.sweep.dir=/proc/x"], "hydra.sweep.dir", "writable directory"),
    # seeds beyond numpy's range, in every key that holds seeds
    (["seed=4294967296"], "seed", "[0, 4294967295]"),
    (["seed=4.294967296e9"], "seed", "[0, 4294967295]"),
    (["-m", "seed=0,4294967296"], "seed", "[0, 4294967295]"),
    (["eval.setting_seeds=[0,4294967296]"], "eval.setting_seeds", "[0, 4294967295]"),
    (["optuna", "tune.seeds=[4294967296]"], "tune.seeds", "[0, 4294967295]"),
    (["optuna", "tune.sampler_seed=-1"], "tune.sampler_seed", "[0, 4294967295]"),
    (["validate", "validate.setting_seed=4294967296"], "validate.setting_seed", "4294967295"),
    # a non-integer for an integer key, plain and in a sweep
    (["train.timesteps=1.5"], "train.timesteps", "not 1.5"),
    (["-m", "seed=0", "train.timesteps=1e5,2.5"], "train.timesteps=2.5", "an integer"),
    # a comma in results_dir is no sweep over results dirs (table would label B's row with A's
    # numbers)
    (["table", "-m", "experiment=headline", "seed=0", "results_dir=A,B"], "results_dir=A,B", "one"),
    (["-m", "seed=0", "results_dir=A,B"], "results_dir=A,B", "accepted one directory"),
    # nan or inf for a float key: refused before the run starts, not inside the job
    (["pid.kp=nan"], "pid.kp=nan", "a finite number"),
    (["sim.step_ms=inf"], "sim.step_ms=inf", "accepted a value in [0.001, 10] [ms]"),
    (
        ["sim.noise_tau_ms=-inf"],
        "sim.noise_tau_ms=-inf",
        "accepted a value in [0.001, 1000] [ms]",
    ),  # its own bound
    (["algo.learning_rate=inf"], "algo.learning_rate=inf", "a finite number"),
    (["algo.ent_coef=inf"], "algo.ent_coef=inf", "a finite number"),
    (["state.resonator_hz=[60,inf]"], "state.resonator_hz", "a finite number"),
    (["-m", "seed=0", "pid.ki=0,nan"], "pid.ki=nan", "a finite number"),
    # a typo'd key, an out-of-range value
    (["train.timestep=100"], "train.timestep", "accepted keys under 'train'"),
    (["reward.alpha=2"], "reward.alpha", "[0, 1]"),
]


@pytest.mark.parametrize("args, key, accepted", BAD_IN_PROCESS, ids=lambda a: str(a)[:40])
def test_bad_input_in_process_is_one_line_exit_2_and_writes_nothing(
    tmp_path, monkeypatch, capsys, args, key, accepted
):
    """``main`` as the console script calls it: one line naming the key and what is
    accepted, exit 2, and nothing written (neither the results dir nor the working dir)."""
    from mu2e_ablate.cli import main

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "results"
    lead = 1 if "=" not in args[0] else 0
    code = main([*args[:lead], f"results_dir={out}", *args[lead:]])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error: "), err
    assert key in lines[0] and "accepted" in lines[0] and accepted in lines[0], err
    assert len(lines[0]) < 1000, "a long value is shown shortened"
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("value", ["/tmp/a b", "/tmp/é", "/tmp/a é~#;&", "/tmp/a%b@c:d"], ids=repr)
def test_a_path_with_spaces_or_non_ascii_works_as_typed(value):
    """Quoting is not needed for a value without Hydra's own characters: it arrives whole."""
    from mu2e_ablate.config.compose import compose_run, normalize_overrides

    assert compose_run([f"results_dir={value}"])[1].results_dir == value
    once = normalize_overrides(["-m", f"results_dir={value}"])
    assert normalize_overrides(once) == once  # idempotent: every command may normalize


@pytest.mark.parametrize("value", ["/tmp/é,b", "[é", "a'b é"], ids=repr)
def test_the_quoting_an_unparsable_value_is_shown_works(value):
    """The error names the quoting; typed as shown (the shell's outer quotes removed),
    the value arrives whole."""
    from mu2e_ablate.config.bounds import ConfigError
    from mu2e_ablate.config.compose import compose_run

    with pytest.raises(ConfigError) as refused:
        compose_run([f"results_dir={value}"])
    message = str(refused.value)
    assert "\n" not in message and "in the shell: '" in message
    shown = message.rsplit("in the shell: '", 1)[1].removesuffix("')")
    assert compose_run([shown])[1].results_dir == value


def test_an_exact_integer_in_scientific_notation_is_an_integer():
    from mu2e_ablate.config.compose import compose_run, normalize_overrides

    run = compose_run(["train.timesteps=1e6", "train.spills=2.5e1", "algo.batch_size=1.72e3"])[1]
    assert (run.train.timesteps, run.train.spills, run.algo.batch_size) == (1_000_000, 25, 1720)
    assert isinstance(run.train.timesteps, int)
    assert normalize_overrides(["train.timesteps=1e5,2.5e3", "seed=1e0"]) == [
        "train.timesteps=100000,2500",
        "seed=1",
    ]
    # float keys, non-integers and non-literals are left to Hydra and the schema
    kept = ["reward.alpha=1e-1", "train.timesteps=1.5", "seed=range(0,3)", "train.timesteps=abc"]
    assert normalize_overrides(kept) == kept


def _help_sections(text: str) -> dict[str, list[str]]:
    """``--help``'s sections: heading (up to its colon or parenthesis) -> its indented lines."""
    sections: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line and not line.startswith(" "):
            current = line.split(":", 1)[0].split(" (", 1)[0]
            sections[current] = []
        elif line.strip() and current is not None:
            sections[current].append(line)
    return sections


def _listing(lines: list[str]) -> dict[str, list[str]]:
    """``  name       a, b, c`` lines -> {name: [a, b, c]}."""
    out = {}
    for line in lines:
        name, _, options = line.strip().partition(" ")
        out[name] = [o.strip() for o in options.split(",")]
    return out


def test_help_lists_the_commands_options_and_sweeps_there_are_and_its_examples_parse(
    monkeypatch, tmp_path
):
    """Every line of ``--help`` parsed: its commands are the registry's, each group's options
    are the files of its directory, its sweeps load, and each example's command and
    overrides parse (a run's compose into the row it names)."""
    import shlex

    from mu2e_ablate.cli import COMMANDS, help_text
    from mu2e_ablate.config.compose import compose_run, normalize_overrides
    from mu2e_ablate.config.paths import CONF_DIR, SWEEPS_DIR, config_groups
    from mu2e_ablate.experiment.named_sweeps import named_sweep

    monkeypatch.chdir(tmp_path)  # no user dirs: the package's options alone
    for env in ("MU2E_CONF_DIR", "MU2E_SWEEPS_DIR"):
        monkeypatch.delenv(env, raising=False)
    sections = _help_sections(help_text())
    commands = [line.split()[0] for line in sections["commands"]]
    assert commands == list(COMMANDS)
    for line, name in zip(sections["commands"], commands):
        assert line.split(None, 1)[1] == COMMANDS[name].summary
    groups = _listing(sections["config groups"])
    assert set(groups) == set(config_groups())
    for group, options in groups.items():
        assert options == sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml")), group
    other = _listing(sections["other files of conf/"])
    assert other["shift"] == sorted(p.stem for p in (CONF_DIR / "shift").glob("*.yaml"))
    sweeps = _listing(sections["named sweeps"])["sweeps"]
    assert sweeps == sorted(p.stem for p in SWEEPS_DIR.glob("*.yaml"))
    for sweep in sweeps:
        assert named_sweep(sweep)["reference"]
    # the examples: mu2e-ablate, a command or an override, and overrides that compose
    examples = [line.split("#")[0].split() for line in sections["examples"] if "#" in line]
    assert len(examples) >= 5 and all(e[0] == "mu2e-ablate" for e in examples)
    kinds = set()
    for example in examples:
        args = shlex.split(" ".join(example[1:]))
        if args[0] in COMMANDS:
            kinds.add(args[0])
            if args[0] == "sweep":
                assert args[1] in sweeps
            continue
        multirun = args[0] == "-m"
        overrides = normalize_overrides(args[1:] if multirun else args)
        assert all("=" in o for o in overrides), example
        kinds.add("-m" if multirun else "run")
        if multirun:  # each value of each swept key is a listed option or a seed
            for key, values in (o.split("=", 1) for o in overrides):
                for value in values.split(","):
                    assert value in groups.get(key, []) or (key == "seed" and value.isdigit())
        else:
            run = compose_run(overrides)[1]
            assert f"experiment={run.row}" in overrides and run.row in groups["experiment"]
    assert {"run", "-m", "sweep", "table"} <= kinds


HYDRA_OVERRIDE_FIRST = [
    ["table", "-m", "experiment=headline", "seed=0"],
    ["figures", "-m", "experiment=headline", "seed=0"],
    ["robustness", "-m", "experiment=headline", "seed=0"],
    ["table", "alpha", "seed=0"],  # a named sweep (5 runs to plan; backend needs the sbx extra)
]


@pytest.mark.parametrize("args", HYDRA_OVERRIDE_FIRST, ids=" ".join)
def test_a_hydra_override_composes_in_a_fresh_process(tmp_path, args):
    """A command whose first composition is Hydra's own config (``hydra.*`` overrides, checked
    with the plan) finds the schemas registered: a fresh interpreter, since registration is
    process state, on an empty results dir, so the one line is the normal "no records" one,
    not ``Could not load 'algo/ppo_schema'``."""
    out = tmp_path / "results"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mu2e_ablate",
            *args,
            "hydra.launcher.n_jobs=1",
            f"results_dir={out}",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=HUNG_S,
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "_schema" not in lines[0], proc.stderr
    assert lines[0].startswith("mu2e-ablate: error: no run records under "), proc.stderr
