"""Records you can trust: a record of other code is retrained, caches are keyed by what
they read, rows belong to the request, no path leaves the results dir, no secret is
written. Each test fails without its fix."""

from __future__ import annotations

import copy
import json
import shutil
from dataclasses import asdict, fields, is_dataclass

import pytest
import yaml
from budgets import SERIAL, TINY, cli, fake_record

from mu2e_ablate.cli import main
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.config.paths import SWEEPS_DIR
from mu2e_ablate.controllers import gains
from mu2e_ablate.experiment.ceilings import ceiling_config
from mu2e_ablate.experiment.locks import RunLock
from mu2e_ablate.experiment.named_sweeps import requested_table
from mu2e_ablate.experiment.planning import plan_sweep
from mu2e_ablate.experiment.record_sets import load_records
from mu2e_ablate.experiment.records import (
    RecordError,
    read_record,
    record_file,
    run_id,
)
from mu2e_ablate.report.table import aggregate
from mu2e_ablate.util.provenance import PACKAGE_DIR

SECRET = "S3CRETpw"
STORAGE = f"tune.storage=postgresql+psycopg2://alice:{SECRET}@127.0.0.1:1/db"


# -- identity: a record of other code is not reused --------------------------------------


@pytest.mark.slow
def test_a_code_change_retrains_the_done_run_unless_reuse_records(tmp_path, pid_results):
    """In a copy of the package: train (on ``pid_results``' PID gains, tuned by this code),
    change the ripple's physics, rerun."""
    copy = tmp_path / "src"
    # __pycache__ too: numba's compiled kernels (valid while kernels.py is unchanged) and the
    # bytecode, not compiled again in the copy; an edited file's bytecode is rebuilt, and the
    # code fingerprint reads the sources, not the caches
    shutil.copytree(PACKAGE_DIR, copy / "mu2e_ablate")
    results = tmp_path / "results"
    shutil.copytree(pid_results / "pid", results / "pid")
    args = ["experiment=headline", "seed=0", f"results_dir={results}", *TINY]
    env = {"PYTHONPATH": str(copy)}
    first = cli(*args, cwd=copy, env=env)
    assert first.returncode == 0, first.stderr[-2000:]
    records = {p.parent.name: json.loads(p.read_text()) for p in results.glob("runs/*/record.json")}
    assert len(records) == 2  # the run and its ceiling
    # Double every ripple line's amplitude (the experiment of the issue)
    disturbance = copy / "mu2e_ablate" / "sim" / "disturbance.py"
    text = disturbance.read_text()
    assert "ripple_tune" in text
    disturbance.write_text(
        text.replace("np.asarray(cfg.ripple_tune)", "2.0 * np.asarray(cfg.ripple_tune)", 1)
    )
    assert disturbance.read_text() != text, "the edit must change the physics"
    again = cli(*args, cwd=copy, env=env)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "trains again: its record was made by other code" in again.stdout
    assert "skipped" not in again.stdout
    after = {p.parent.name: json.loads(p.read_text()) for p in results.glob("runs/*/record.json")}
    assert set(after) == set(records)  # the same run ids: the config did not change
    for rid, record in after.items():
        assert record["code_fingerprint"] != records[rid]["code_fingerprint"]
        assert record["sdf_noise"] != records[rid]["sdf_noise"]  # the new physics
    # the PID was tuned anew for the new code: two gains files
    assert len(list((results / "pid").glob("mu2e-*.yaml"))) == 2
    # Reuse is an explicit choice: with the original code back, the records are kept
    disturbance.write_text(text)
    reuse = cli(*args, "reuse_records=true", cwd=copy, env=env)
    assert reuse.returncode == 0 and "skipped (done before)" in reuse.stdout


def test_table_refuses_a_mix_of_code_versions_in_one_line(tmp_path, capsys):
    request, _ = requested_table(["alpha", "seed=0", f"results_dir={tmp_path}"])
    for i, row in enumerate(request.rows):
        fake_record(tmp_path, row.run_ids[0], 0, float(i))
    other = tmp_path / "runs" / request.rows[0].run_ids[0] / "record.json"
    record = json.loads(other.read_text())
    other.write_text(json.dumps({**record, "code_fingerprint": "00000000abcd"}))
    # in this process, as the console script calls it
    code = main(["table", "alpha", "seed=0", f"results_dir={tmp_path}"])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error: ")
    assert "00000000abcd" in lines[0] and "reuse_records=true" in lines[0]
    assert not (tmp_path / "tables").exists()
    code = main(["table", "alpha", "seed=0", f"results_dir={tmp_path}", "reuse_records=true"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "00000000abcd" in out and "mixes records of several code versions" in out


# -- caches keyed by what they read ---------------------------------------------------------


def test_gains_files_are_keyed_by_the_tuning_settings_and_the_code(tmp_path, monkeypatch):
    base = ["experiment=headline", f"results_dir={tmp_path}"]
    three = compose_run([*base, "pid.tune_iterations=3"])[1]
    four = compose_run([*base, "pid.tune_iterations=4"])[1]
    other_seeds = compose_run([*base, "pid.tune_iterations=3", "eval.setting_seeds=[0,1]"])[1]
    paths = {gains.gains_path(r) for r in (three, four, other_seeds)}
    assert len(paths) == 3
    assert gains.pidr_path(three) != gains.pidr_path(four)  # PID+R starts from that PID
    same_pid = compose_run([*base, "pid.tune_iterations=3", "pid.pidr_iterations=7"])[1]
    assert gains.gains_path(same_pid) == gains.gains_path(three)  # PID+R's own key only
    assert gains.pidr_path(same_pid) != gains.pidr_path(three)
    before = (gains.gains_path(three), gains.pidr_path(three))
    monkeypatch.setattr(gains, "code_fingerprint", lambda: "another-code")
    assert gains.gains_path(three) != before[0] and gains.pidr_path(three) != before[1]


class _Captured(Exception):
    """Raised by a stand-in for a tuning function, with the arguments it was given."""


def _plain(value):
    """A tuning argument as plain data, to compare two calls."""
    if is_dataclass(value):
        return asdict(value)
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def _tuning_inputs(run, monkeypatch) -> tuple[list, list]:
    """What the PID's gradient tuning is given for ``run`` (its simulator, start gains,
    setting seeds, episodes, iterations, learning rate), and what PID+R's is given (the
    tuned PID standing for the gains of ``pid.kp``... as they start), captured from the calls."""
    from mu2e_ablate.controllers import tuning
    from mu2e_ablate.controllers.pid import PidGains

    def capture(*args, **kwargs):
        kwargs.pop("progress", None)
        raise _Captured([_plain(a) for a in (*args, *kwargs.values())])

    monkeypatch.setattr(gains, "tune_pid_gradient", capture)
    monkeypatch.setattr(tuning, "tune_linear_gradient", capture)
    with pytest.raises(_Captured) as pid:
        gains.tune_and_write(run, show_progress=False)
    start = PidGains(run.pid.kp, run.pid.ki, run.pid.kd)
    monkeypatch.setattr(gains, "tuned_gains", lambda *_, **__: start)
    with pytest.raises(_Captured) as pidr:
        gains.tuned_pidr(run, show_progress=False)
    monkeypatch.undo()
    return pid.value.args[0], pidr.value.args[0]


def _another(value):
    """A different value of the same type (a list: its last element changed)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 1.1 + 1e-3
    if isinstance(value, str):
        return value + "x"
    if isinstance(value, list):
        if all(isinstance(v, int) for v in value):
            return [*value, max(value, default=0) + 1]  # one more setting seed
        return [*value[:-1], _another(value[-1])]
    raise TypeError(value)


def test_the_gains_keys_cover_every_input_of_the_pid_and_pidr_tunings(tmp_path, monkeypatch):
    """Every key of ``sim``, ``pid`` and ``eval`` changed in turn: wherever the PID's tuning
    is given something else, the gains file's key changes, and wherever PID+R's is, its
    weights file's key."""
    run = compose_run(["experiment=headline", f"results_dir={tmp_path}"])[1]
    base_pid, base_pidr = _tuning_inputs(run, monkeypatch)
    base = (gains.gains_path(run), gains.pidr_path(run))
    read_pid, read_pidr = set(), set()
    for section in ("sim", "pid", "eval"):
        for f in fields(getattr(run, section)):
            key = f"{section}.{f.name}"
            if key == "pid.gains_file":  # "auto": the key's own file
                continue
            other = copy.deepcopy(run)
            setattr(
                getattr(other, section), f.name, _another(getattr(getattr(run, section), f.name))
            )
            pid_inputs, pidr_inputs = _tuning_inputs(other, monkeypatch)
            if pid_inputs != base_pid:
                read_pid.add(key)
                assert gains.gains_path(other) != base[0], f"{key} is not in the PID's key"
            if pid_inputs != base_pid or pidr_inputs != base_pidr:
                read_pidr.add(key)
                assert gains.pidr_path(other) != base[1], f"{key} is not in PID+R's key"
    # the PID's tuning reads every simulator key, the start gains, its settings and the
    # seeds; PID+R's those and its own settings
    sim_keys = {f"sim.{f.name}" for f in fields(run.sim)}
    pid_keys = {
        f"pid.{k}" for k in ("kp", "ki", "kd", "tune_iterations", "tune_episodes", "tune_lr")
    }
    assert sim_keys | pid_keys | {"eval.setting_seeds"} <= read_pid
    assert read_pid | {"pid.pidr_iterations", "pid.pidr_lr"} <= read_pidr
    # what they do not read leaves the gains files shared
    for override in ("seed=3", "eval.episodes=5", "train.timesteps=1000", "pid.pidr_lr=0.5"):
        other = compose_run(["experiment=headline", f"results_dir={tmp_path}", override])[1]
        assert gains.gains_path(other) == base[0], override
    for override in ("seed=3", "eval.episodes=5", "train.timesteps=1000", "state=pid"):
        other = compose_run(["experiment=headline", f"results_dir={tmp_path}", override])[1]
        assert gains.pidr_path(other) == base[1], override


# -- rows belong to the request ---------------------------------------------------------


def test_a_records_ceiling_is_read_back_only_when_done_with_its_model(tmp_path):
    from mu2e_ablate.experiment.ceilings import ceiling_record

    fake_record(tmp_path, "aaaaaaaaaaaa", 0)
    rl = json.loads((tmp_path / "runs" / "aaaaaaaaaaaa" / "record.json").read_text())
    assert ceiling_record(tmp_path, rl)["run_id"] == "aaaaaaaaaaaa"  # no ceiling id: its own
    rl["ceiling_run_id"] = "bbbbbbbbbbbb"
    with pytest.raises(RecordError, match="ceiling record .*bbbbbbbbbbbb.* is missing"):
        ceiling_record(tmp_path, rl)
    fake_record(tmp_path, "bbbbbbbbbbbb", 0)
    assert ceiling_record(tmp_path, rl)["run_id"] == "bbbbbbbbbbbb"
    (tmp_path / "runs" / "bbbbbbbbbbbb" / "model.zip").unlink()
    with pytest.raises(RecordError, match="has no done record with a model"):
        ceiling_record(tmp_path, rl)


def test_a_row_served_by_another_rows_ceiling_does_not_vanish(tmp_path):
    """bptt_headline's run is the headline's ceiling: one record, two places in the table."""
    request, _ = requested_table(["paper_table", "seed=3", f"results_dir={tmp_path}"])
    headline, bptt = request.row("headline"), request.row("bptt_headline")
    _, headline_cfg = compose_run(["experiment=headline", "seed=3", f"results_dir={tmp_path}"])
    assert run_id(ceiling_config(headline_cfg)) == bptt.run_ids[0]
    fake_record(tmp_path, headline.run_ids[0], 3)
    fake_record(tmp_path, bptt.run_ids[0], 3)
    frame = aggregate(load_records(tmp_path, request), request).set_index("row")
    assert frame.loc["headline", "n_seeds"] == 1 and frame.loc["bptt_headline", "n_seeds"] == 1
    assert frame.loc["ema01", "missing_seeds"] == "3"  # every other row says it is missing


@pytest.mark.parametrize("sweep", sorted(p.stem for p in SWEEPS_DIR.glob("*.yaml")))
def test_each_shipped_sweep_writes_its_rows_in_order_named_by_what_differs(sweep, tmp_path):
    spec = yaml.safe_load((SWEEPS_DIR / f"{sweep}.yaml").read_text())
    request, _ = requested_table([sweep, "seed=0,1", f"results_dir={tmp_path}"])
    labels = [r.label for r in request.rows]
    assert len(set(labels)) == len(labels)  # no two rows share a name
    axes = [o for o in spec.get("overrides", []) if "," in o]
    if axes:  # e.g. alpha: the overrides' values, in the sweep's order
        key, values = axes[0].split("=", 1)
        assert labels == [f"{key}={v}" for v in values.split(",")]
    else:
        assert labels == list(spec["experiments"])
    assert request.reference == spec["reference"] and spec["reference"] in labels
    for i, row in enumerate(request.rows):
        for seed, rid in zip(row.seeds, row.run_ids):
            fake_record(tmp_path, rid, seed, vs_pid=float(i + seed))
    frame = aggregate(load_records(tmp_path, request), request)
    assert list(frame["row"]) == labels
    assert list(frame.loc[frame["reference"], "row"]) == [spec["reference"]]
    reference = frame.set_index("row").loc[spec["reference"]]
    assert reference["vs_pid_mean"] == pytest.approx(labels.index(spec["reference"]) + 0.5)
    # every other row is compared with the declared reference, paired by seed
    diffs = frame.set_index("row")["diff_vs_reference_mean"].drop(spec["reference"])
    want = [
        i - labels.index(spec["reference"])
        for i, lab in enumerate(labels)
        if lab != spec["reference"]
    ]
    assert list(diffs) == pytest.approx(want)


def test_a_repeated_sweep_value_is_refused_in_one_line():
    with pytest.raises(ConfigError, match=r"seed=0,0 lists 0 more than once"):
        plan_sweep(["experiment=headline", "seed=0,0"])


# -- nothing outside results_dir --------------------------------------------------------


def test_a_record_whose_run_id_is_a_path_is_refused(tmp_path, capsys):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "curve.csv").write_text("timesteps,eval_sdf\n1,0.5\n")
    results = tmp_path / "results"
    # the paper table's headline run of seed 0 (its id, without planning the whole table)
    rid = run_id(compose_run(["experiment=headline", "seed=0", f"results_dir={results}"])[1])
    fake_record(results, rid, 0)
    path = results / "runs" / rid / "record.json"
    record = json.loads(path.read_text())
    path.write_text(json.dumps({**record, "run_id": "../../outside"}))
    with pytest.raises(RecordError, match="run_id='../../outside'.*12 hex digits"):
        read_record(path)
    # the command line (in this process, as the console script calls it): one line, exit 2,
    # nothing drawn
    code = main(["figures", "seed=0", f"results_dir={results}"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "12 hex digits" in err
    assert not (results / "figures").exists()
    # a run directory that is a link to elsewhere is refused too
    path.write_text(json.dumps(record))
    shutil.rmtree(path.parent)
    path.parent.symlink_to(outside, target_is_directory=True)
    with pytest.raises(RecordError, match="leads outside"):
        record_file(results, record, "curve.csv")


def test_a_record_copied_to_another_run_directory_is_refused(tmp_path):
    fake_record(tmp_path, "0123456789ab", 0)
    moved = tmp_path / "runs" / "ba9876543210"
    shutil.copytree(tmp_path / "runs" / "0123456789ab", moved)
    with pytest.raises(RecordError, match="not its directory's"):
        read_record(moved / "record.json")


# -- no secret on disk or in a message, and a lock in a sweep ----------------------------------


@pytest.mark.slow
def test_a_storage_password_is_never_written_and_a_held_run_is_missing_not_an_error(
    tmp_path, pid_results
):
    results = tmp_path / "results"
    shutil.copytree(pid_results / "pid", results / "pid")  # tuned gains: the runs train
    run = cli("experiment=headline", "seed=0", f"results_dir={results}", STORAGE, *TINY)
    assert run.returncode == 0, run.stderr[-2000:]
    config = yaml.safe_load(next(results.glob("runs/*/config.yaml")).read_text())
    assert config["tune"]["storage"] == "postgresql+psycopg2://alice:***@127.0.0.1:1/db"
    # A multirun with the secret whose run another process holds: the job warns, the sweep
    # reports the run missing (exit 1), and Hydra's bookkeeping keeps no copy of the URL.
    _, cfg = compose_run(["experiment=headline", "seed=1", f"results_dir={results}", *TINY])
    with RunLock(results / "runs" / run_id(cfg)):
        sweep = cli(  # refused at once, not waited for (experiment.locks)
            "-m",
            "experiment=headline",
            "seed=1",
            f"results_dir={results}",
            STORAGE,
            *TINY,
            SERIAL,
            env={"MU2E_LOCK_WAIT_S": "0"},
        )
    assert sweep.returncode == 1, sweep.stderr[-2000:]
    assert (
        "mu2e-ablate: warning: run" in sweep.stderr and "being trained by another" in sweep.stderr
    )
    assert f"runs not done: {run_id(cfg)}" in sweep.stderr
    assert SECRET not in run.stdout + run.stderr + sweep.stdout + sweep.stderr
    for path in tmp_path.rglob("*"):
        if path.is_file():
            assert SECRET.encode() not in path.read_bytes(), path
