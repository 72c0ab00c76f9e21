"""No storage password anywhere: on disk (records, configs, bench.json, Hydra's bookkeeping,
temporary files) or in any output (messages, Hydra's job-error line, tracebacks), for every
command and failure path (issue 30, item 4). One function redacts (``util.redact``), at the
places every writer and message goes through."""

from __future__ import annotations

import shutil
import tempfile

import pytest
from budgets import SERIAL, TINY

from mu2e_ablate.cli import main
from mu2e_ablate.util.redact import forget_secrets, redact, remember_secrets

PW = "Zq7xVbNw3Kp"
"""A password no other text holds."""
URL = f"postgresql+psycopg2://alice:{PW}@127.0.0.1:1/db"  # nothing listens on port 1
BPTT = ["experiment=bptt_headline", *TINY, "train.bptt_steps=1", "train.bptt_spills=2"]


@pytest.mark.parametrize(
    "text",
    [
        URL,
        f"postgresql://alice:p@{PW}@host/db",  # an @ inside the password
        f"postgresql://host/db?password={PW}&user=alice",  # in the query, unquoted
        f"postgresql://host/db?sslmode=off&pwd={PW}",
        f"['tune.storage={URL}', 'seed=0']",  # as Hydra's job-error line shows overrides
        f"tune.storage={URL},x",  # a trailing ,x: a sweep over two storages
    ],
)
def test_the_patterns_mask_every_form_of_a_password(text):
    assert PW not in redact(text) and "***" in redact(text)


def test_a_remembered_password_is_masked_wherever_it_appears_and_in_pieces():
    """Once on the command line, a password is masked in any text later, and its pieces at
    Hydra's special characters (a message that split the URL at a comma)."""
    try:
        remember_secrets([f"tune.storage=postgresql://alice:{PW},{PW[::-1]}@h/db"])
        assert redact(f"could not parse '{PW}' near ',{PW[::-1]}@h'").count("***") == 2
    finally:
        forget_secrets()
    assert redact(f"'{PW}'") == f"'{PW}'"  # forgotten at the end of the command


def _run(capsys, *args: str) -> tuple[int, str]:
    code = main(list(args))
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_no_password_on_disk_or_in_any_output_for_every_command_and_failure(
    tmp_path, monkeypatch, capsys, pid_results
):
    """A run, a multirun, a named sweep (its table, figures and bench.json), ``table``,
    ``optuna`` with an unreachable storage, malformed URLs, and a job that fails (Hydra's
    ``Error executing job with overrides`` line and its traceback): the password in
    ``tune.storage`` is nowhere in what they print or write, temporary files included."""
    import mu2e_ablate.experiment.app as app

    monkeypatch.chdir(tmp_path)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # the system's temp dir, watched
    results = tmp_path / "results"
    shutil.copytree(pid_results / "pid", results / "pid")
    base = [f"results_dir={results}", f"tune.storage={URL}"]
    outputs, codes = [], {}

    def cli(name: str, *args: str) -> None:
        codes[name], out = _run(capsys, *args)
        outputs.append(out)

    cli("run", *base, *BPTT, "seed=0")
    sweep = tmp_path / "mine.yaml"
    sweep.write_text("experiments: [bptt_headline]\nseeds: [0]\nreference: bptt_headline\n")
    cli("sweep", "sweep", str(sweep), *base, *BPTT[1:], SERIAL)
    cli("table", "table", "-m", *base, *BPTT, "seed=0")
    cli("optuna", "optuna", *base[:1], "pid.tune_episodes=1", f"tune.storage={URL}?password={PW}")
    for i, bad in enumerate(
        [f"{URL},x", f"postgresql://alice:p@{PW}@h/db", f"postgresql://h/db?password={PW}&u=a"]
    ):
        cli(f"malformed{i}", f"results_dir={results}", f"tune.storage={bad}", *BPTT, "seed=0")

    def failing(cfg):
        raise RuntimeError(f"the job failed, naming its storage {cfg.tune.storage}")

    monkeypatch.setattr(app, "run", failing)
    cli("failed_run", *base, *BPTT, "seed=1")
    cli("failed_multirun", "-m", *base, *BPTT, "seed=2", SERIAL)
    monkeypatch.undo()

    assert codes["run"] == 0 and codes["sweep"] == 0 and codes["table"] == 0, codes
    assert codes["optuna"] == 2 and codes["failed_run"] == 1, codes
    text = "\n".join(outputs)
    assert "Error executing job with overrides" in text  # Hydra's line was shown, masked
    assert "alice:***@127.0.0.1:1/db" in text
    assert PW not in text
    assert (results / "bench" / "bench.json").is_file() and (results / "multirun").is_dir()
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(written) > 10
    assert [p for p in written if PW.encode() in p.read_bytes()] == []
    assert [p for p in tmp_path.rglob("*") if PW in p.name] == []
    assert list(tmp.iterdir()) == []  # no temporary multirun file left behind
