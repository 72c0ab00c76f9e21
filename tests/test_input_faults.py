"""Bad input found by a probe of a new user's mistakes (issue 30, items 3 and 4): each is one
line ``mu2e-ablate: error: ...`` naming the key or file and what is accepted, exit 2, before
any work where it can be known, and nothing half-written."""

from __future__ import annotations

import errno
import os
import zipfile
from pathlib import Path

import pytest
from budgets import SERIAL as SERIAL_ARG
from budgets import TINY, fake_record

from mu2e_ablate.cli import EXIT_BAD_INPUT, main
from mu2e_ablate.config.bounds import PATH_MAX
from mu2e_ablate.experiment.named_sweeps import requested_table
from mu2e_ablate.experiment.records import RESULTS_ROOM

BPTT = ["experiment=bptt_headline", *TINY, "train.bptt_steps=1", "train.bptt_spills=2"]


def _one_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error: "), lines
    return lines[0]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_a_read_only_runs_dir_is_one_line_before_any_work(tmp_path, monkeypatch, capsys):
    """``runs/`` that takes no new directory (a read-only mount; a mode bit would not stop
    root): refused before the PID is tuned, not an ``OSError`` inside the job."""
    results = tmp_path / "results"
    runs = results / "runs"
    runs.mkdir(parents=True)
    real_mkdir = os.mkdir

    def read_only(path, *args, **kwargs):
        if Path(path).parent == runs:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", read_only)
    monkeypatch.chdir(tmp_path)
    assert main([f"results_dir={results}", *BPTT]) == EXIT_BAD_INPUT
    line = _one_line(capsys)
    assert "results_dir" in line and str(runs) in line and "Read-only" in line, line
    assert "accepted a writable directory" in line
    assert _tree(tmp_path) == ["results", "results/runs"]


def test_a_results_dir_too_long_for_the_files_below_it_is_one_line(tmp_path, monkeypatch, capsys):
    """A ``results_dir`` the OS takes, but whose run files would pass PATH_MAX: refused
    before the work (it was ``File name too long`` inside the job, then a second message)."""
    monkeypatch.chdir(tmp_path)
    room = PATH_MAX - 1 - RESULTS_ROOM
    parts, size = [], len(str(tmp_path)) + 1
    while size < room + 10:
        parts.append("d" * min(200, room + 10 - size))
        size += len(parts[-1]) + 1
    results = tmp_path.joinpath(*parts)
    assert room < len(str(results)) < PATH_MAX - 100
    assert main([f"results_dir={results}", *BPTT]) == EXIT_BAD_INPUT
    line = _one_line(capsys)
    assert "results_dir=" in line and f"accepted a path of at most {room} bytes" in line, line
    assert list(tmp_path.iterdir()) == []


def _fake_rows(results: Path, args: list[str]) -> list[Path]:
    """Done records of every row of the table ``args`` ask for, each with a model.zip that
    is a whole zip archive; their model files."""
    request, _ = requested_table(args)
    models = []
    for i, row in enumerate(request.rows):
        fake_record(results, row.run_ids[0], 0, float(i))
        model = results / "runs" / row.run_ids[0] / "model.zip"
        with zipfile.ZipFile(model, "w") as archive:
            archive.writestr("data", "{}" * 500)
        models.append(model)
    return models


@pytest.mark.parametrize("command", ["figures", "robustness"])
def test_a_truncated_model_is_one_line_before_anything_is_written(tmp_path, capsys, command):
    """A ``model.zip`` cut short (a copy that stopped, a full disk): one line naming it,
    before the first figure or score, not SB3's ``ValueError`` after some are written."""
    args = ["alpha", "seed=0", f"results_dir={tmp_path}"]
    model = _fake_rows(tmp_path, args)[-1]
    model.write_bytes(model.read_bytes()[: model.stat().st_size // 2])
    before = _tree(tmp_path)
    assert main([command, *args]) == EXIT_BAD_INPUT
    line = _one_line(capsys)
    assert f"model file {model} is corrupt" in line and "accepted the model.zip" in line, line
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("command", ["figures", "robustness"])
def test_a_foreign_zip_as_model_is_one_line_before_anything_is_written(tmp_path, capsys, command):
    """A whole zip that is no saved model (no ``data`` member, as SB3 writes in every one):
    one line naming it, as a truncated one is."""
    args = ["alpha", "seed=0", f"results_dir={tmp_path}"]
    model = _fake_rows(tmp_path, args)[-1]
    with zipfile.ZipFile(model, "w") as archive:
        archive.writestr("notes.txt", "a user's own archive")
    before = _tree(tmp_path)
    assert main([command, *args]) == EXIT_BAD_INPUT
    line = _one_line(capsys)
    assert (
        f"model file {model} is not a whole saved model" in line
        and "accepted the model.zip" in line
    )
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("content", ["truncated", "foreign", "unpicklable"])
def test_load_agent_names_the_model_file_it_cannot_load(tmp_path, content):
    """Every command loads a trained model through ``load_agent``: a file cut short, a zip
    of someone else's and a zip whose ``data`` SB3 cannot read are each a ``ModelFileError``
    naming the file (the CLI's one line), never the library's own traceback."""
    from mu2e_ablate.agents.algorithms import load_agent
    from mu2e_ablate.errors import ModelFileError

    model = tmp_path / "model.zip"
    with zipfile.ZipFile(model, "w") as archive:
        archive.writestr("notes.txt" if content == "foreign" else "data", "{}" * 500)
    if content == "truncated":
        model.write_bytes(model.read_bytes()[:100])
    expected = {
        "truncated": "is corrupt",
        "foreign": "is not a whole saved model",
        "unpicklable": "cannot be loaded as a ppo model",
    }[content]
    with pytest.raises(ModelFileError, match=f"model file {model} {expected}.*accepted the model"):
        load_agent({"algo": "ppo"}, model)


def test_a_run_dir_linked_outside_the_results_dir_is_neither_tabled_nor_skipped(tmp_path, capsys):
    """``runs/<id>`` a symbolic link to a done run elsewhere: ``table`` refuses it, a run
    refuses to skip it as done, a sweep refuses before launching; one line each."""
    results, elsewhere = tmp_path / "results", tmp_path / "elsewhere"
    args = ["alpha", "seed=0", f"results_dir={results}"]
    _fake_rows(results, args)
    request, _ = requested_table(args)
    rid = request.rows[0].run_ids[0]
    elsewhere.mkdir()
    (results / "runs" / rid).rename(elsewhere / rid)
    (results / "runs" / rid).symlink_to(elsewhere / rid)
    before = _tree(tmp_path)
    assert main(["table", *args]) == EXIT_BAD_INPUT
    line = _one_line(capsys)
    assert f"{results / 'runs' / rid} leads outside" in line and "accepted run dir" in line, line
    assert main(["sweep", *args, SERIAL_ARG]) == EXIT_BAD_INPUT
    assert "leads outside" in _one_line(capsys)
    assert _tree(tmp_path) == before


HAND_EDITS = {
    "seed": ("seed", "3", "seed='3' (str): accepted an integer"),
    "sdf_agent": ("sdf_agent", None, "sdf_agent=None (NoneType): accepted a finite number"),
    "features": ("features", "P", "features='P' (str): accepted a list of the state features"),
    "unknown feature": (
        "features",
        ["P", "Bogus"],
        "features=['P', 'Bogus'] (list): accepted a list of the state features P, I, D, Act,",
    ),
    "config.state.features": (
        "config.state.features",
        ["Bogus"],
        "config.state.features=['Bogus'] (list): accepted a list of the state features",
    ),
    "config": ("config", ..., "missing ['config']"),
    "eval_episodes": ("eval_episodes", ..., "missing ['eval_episodes']"),
    "config.sim": ("config.sim", [], "config.sim=[] (list): accepted a mapping"),
    "config.sim.n_steps": (
        "config.sim.n_steps",
        "x",
        "config.sim.n_steps='x' (str): accepted an integer",
    ),
    "pid_gains.kp": ("pid_gains.kp", ..., "missing 'pid_gains.kp'"),
}


def _edit(record: dict, key: str, value: object) -> None:
    """Set (``...``: delete) the dotted ``key`` of ``record``, as a hand edit would."""
    *parents, name = key.split(".")
    for parent in parents:
        record = record[parent]
    if value is ...:
        del record[name]
    else:
        record[name] = value


@pytest.mark.parametrize("edit", list(HAND_EDITS))
@pytest.mark.parametrize("command", ["table", "figures", "robustness"])
def test_a_hand_edited_done_record_is_one_line_naming_its_file_and_key(
    tmp_path, capsys, command, edit
):
    """A done record with a key of the wrong type or without a key a reader takes (``config``
    and ``eval_episodes`` among them, which figures and robustness read): one line naming
    the file and the key, exit 2, nothing written; not a traceback."""
    import json

    args = ["-m", "experiment=headline", "seed=0", f"results_dir={tmp_path}"]
    request, _ = requested_table(args)
    (rid,) = request.rows[0].run_ids
    fake_record(tmp_path, rid, 0)
    path = tmp_path / "runs" / rid / "record.json"
    record = json.loads(path.read_text())
    key, value, said = HAND_EDITS[edit]
    _edit(record, key, value)
    path.write_text(json.dumps(record))
    before = _tree(tmp_path)
    assert main([command, *args]) == EXIT_BAD_INPUT
    line = _one_line(capsys)
    assert f"run record {path}" in line and said in line, line
    assert _tree(tmp_path) == before


def test_a_hand_edited_record_among_done_ones_is_named_and_counts_as_missing(tmp_path, capsys):
    """Beside done records, the edited one is named in one line and its seed is missing."""
    import json

    args = ["-m", "experiment=headline", "seed=0,1", f"results_dir={tmp_path}"]
    request, _ = requested_table(args)
    for seed, rid in zip(request.rows[0].seeds, request.rows[0].run_ids):
        fake_record(tmp_path, rid, seed)
    path = tmp_path / "runs" / request.rows[0].run_ids[1] / "record.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "seed": "1"}))
    assert main(["table", *args]) == 0
    out = capsys.readouterr().out
    assert f"unreadable (counts as missing): run record {path} has seed='1'" in out, out
    assert "missing: row headline seeds 1" in out, out


def _break_curve(run: Path, outside: Path) -> str:
    (run / "curve.csv").write_bytes(b"\x00\xff\x00 not a curve")
    return f"curve file {run / 'curve.csv'} is no learning curve"


def _curve_without_sdf(run: Path, outside: Path) -> str:
    (run / "curve.csv").write_text("timesteps,eval\n1720,0.8\n")
    return f"curve file {run / 'curve.csv'} is no learning curve (no numeric column eval_sdf)"


def _curve_linked_out(run: Path, outside: Path) -> str:
    (outside / "curve.csv").write_text("timesteps,eval_sdf\n1720,0.8\n")
    (run / "curve.csv").unlink()
    (run / "curve.csv").symlink_to(outside / "curve.csv")
    return f"{run / 'curve.csv'} leads outside"


def _model_missing(run: Path, outside: Path) -> str:
    (run / "model.zip").unlink()
    return f"model file {run / 'model.zip'} of done run {run.name} is missing"


@pytest.mark.parametrize(
    "fault", [_break_curve, _curve_without_sdf, _curve_linked_out, _model_missing]
)
def test_figures_that_refuse_leave_the_figures_as_they_were(tmp_path, capsys, fault):
    """A fault ``figures`` finds only when it reads the reference row's curve or model (each
    read after the forest plot is drawn) is one line, exit 2, and no figure is written or
    replaced: every file is read and every figure drawn before the first write."""
    results, outside = tmp_path / "results", tmp_path / "outside"
    outside.mkdir()
    args = ["alpha", "seed=0", f"results_dir={results}"]
    _fake_rows(results, args)
    request, _ = requested_table(args)
    run = results / "runs" / request.row("reward.alpha=0.5").run_ids[0]
    (run / "curve.csv").write_text("timesteps,eval_sdf\n1720,0.81\n3440,0.82\n")
    said = fault(run, outside)
    old = results / "figures" / "alpha" / "forest.png"
    old.parent.mkdir(parents=True)
    old.write_bytes(b"the forest plot of an earlier call")
    before = {p: p.read_bytes() for p in results.rglob("*") if p.is_file()}
    assert main(["figures", *args]) == EXIT_BAD_INPUT
    line = _one_line(capsys)
    assert said in line, line
    assert {p: p.read_bytes() for p in results.rglob("*") if p.is_file()} == before


def test_load_agent_on_a_backend_not_here_is_not_called_a_bad_model_file(tmp_path):
    """A sound model of a backend this machine cannot load (an unknown one here; the sbx
    extra missing elsewhere) is that backend's one line, not advice to delete the run."""
    from mu2e_ablate.agents.algorithms import load_agent
    from mu2e_ablate.config.bounds import ConfigError

    model = tmp_path / "model.zip"
    with zipfile.ZipFile(model, "w") as archive:
        archive.writestr("data", "{}")
    with pytest.raises(ConfigError, match="algo.backend='jaxx' is invalid with algo=ppo"):
        load_agent({"algo": "ppo", "backend": "jaxx"}, model)
