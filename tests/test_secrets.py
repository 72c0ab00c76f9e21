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


# ------------------------------------------- secrets by kind: libpq's connection parameters

LIBPQ_KEYWORDS = (
    "host", "hostaddr", "port", "dbname", "user", "password", "passfile", "require_auth",
    "channel_binding", "connect_timeout", "client_encoding", "options", "application_name",
    "fallback_application_name", "keepalives", "keepalives_idle", "keepalives_interval",
    "keepalives_count", "tcp_user_timeout", "replication", "gssencmode", "sslmode",
    "requiressl", "sslnegotiation", "sslcompression", "sslcert", "sslkey", "sslkeylogfile",
    "sslpassword", "sslcertmode", "sslrootcert", "sslcrl", "sslcrldir", "sslsni",
    "requirepeer", "ssl_min_protocol_version", "ssl_max_protocol_version",
    "min_protocol_version", "max_protocol_version", "krbsrvname", "gsslib", "gssdelegation",
    "scram_client_key", "scram_server_key", "service", "target_session_attrs",
    "load_balance_hosts", "oauth_issuer", "oauth_client_id", "oauth_client_secret",
    "oauth_scope",
)  # fmt: skip
"""Every connection keyword of libpq, as its documentation lists them: PostgreSQL 18,
section 32.1.2 "Parameter Key Words" (https://www.postgresql.org/docs/18/libpq-connect.html
#LIBPQ-PARAMKEYWORDS), with ``requiressl`` of the older versions."""
LIBPQ_SECRETS = {
    "password", "sslpassword", "oauth_client_secret",  # secret values (libpq's own '*')
    "scram_client_key", "scram_server_key",  # keys that authenticate without the password
    "passfile", "sslkey", "sslkeylogfile",  # paths of files holding secrets
}  # fmt: skip
"""Which of them ``redact`` masks, and why: ``util/redact.py``'s comment above SECRET_KEY."""
VALUE = "Vq8rTm2Lx"


@pytest.mark.parametrize("keyword", LIBPQ_KEYWORDS)
def test_every_secret_libpq_keyword_is_masked_and_no_other(keyword):
    """In a URL's query and in libpq's ``keyword=value`` text, beside parameters that stay:
    the value of each secret keyword is masked; every other keyword's text is kept whole
    (host, port, dbname: what a message needs to say which storage failed)."""
    url = f"postgresql://alice@db.example:5432/study?sslmode=require&{keyword}={VALUE}&port=1"
    conninfo = f"host=db.example port=5432 {keyword}={VALUE} dbname=study"
    quoted = f"dbname=study {keyword} = '{VALUE} x\\'y' host=h"  # libpq's quoting
    if keyword in LIBPQ_SECRETS:
        assert redact(url).endswith(f"&{keyword}=***&port=1"), redact(url)
        assert redact(conninfo) == f"host=db.example port=5432 {keyword}=*** dbname=study"
        assert redact(quoted) == f"dbname=study {keyword} = *** host=h"
    else:
        assert redact(url) == url and redact(conninfo) == conninfo and redact(quoted) == quoted


def test_the_documented_list_is_the_installed_libpq_s_and_its_secrets_are_masked():
    """The keywords of the libpq the PostgreSQL driver runs on (``PQconndefaults``) are all
    in ``LIBPQ_KEYWORDS`` (a new one must be classified there), and every keyword libpq
    itself marks secret (its display character ``*``) is in ``LIBPQ_SECRETS``."""
    pq = pytest.importorskip("psycopg.pq")
    options = {o.keyword.decode(): o.dispchar for o in pq.Conninfo.get_defaults()}
    assert set(options) - set(LIBPQ_KEYWORDS) == set()
    assert {k for k, shown in options.items() if shown == b"*"} <= LIBPQ_SECRETS


@pytest.mark.parametrize("special", ["@", ":", "/", "?", "#", "%40", "'", '"', "@:/?#"])
def test_a_url_password_is_masked_whatever_it_holds(special):
    """The user info's password, whatever characters it holds, in the URL and in the
    quoted list Hydra's job-error line shows: the user, host and database stay."""
    password = f"Zq7x{special}VbNw3Kp"
    url = f"postgresql://alice:{password}@db.example:5432/study"
    for text in (url, f"['tune.storage={url}', 'seed=0']"):
        shown = redact(text)
        assert "Zq7x" not in shown and "VbNw3Kp" not in shown, shown
        assert "postgresql://alice:***@db.example:5432/study" in shown


@pytest.mark.parametrize("special", ["@", ":", "?", "#"])
def test_the_storage_error_shows_no_piece_of_the_password(tmp_path, capsys, special):
    """``optuna`` on a storage that cannot be opened: one line, exit 2, the URL masked; a
    password holding ``@`` (which SQLAlchemy and libpq end the password at) is refused
    before the driver reads the rest of it as the host and says so in its error."""
    password = f"Zq7x{special}VbNw3Kp"
    url = f"postgresql://alice:{password}@127.0.0.1:1/db"  # nothing listens on port 1
    code, out = _run(
        capsys, "optuna", f"results_dir={tmp_path}", "pid.tune_episodes=1", f"tune.storage='{url}'"
    )
    assert code == 2 and out.startswith("mu2e-ablate: error: tune.storage="), out
    assert len(out.strip().splitlines()) == 1, out
    assert "Zq7x" not in out and "VbNw3Kp" not in out, out
    assert "postgresql://alice:***@127.0.0.1:1/db" in out
    if special == "@":
        assert "percent-encoded: @ as %40" in out, out
    else:
        assert "Connection refused" in out or "cannot be opened" in out, out


def test_a_remembered_secret_is_masked_as_the_driver_reads_it():
    """A percent-encoded password is masked decoded too (``p%40ss``: the driver reads and
    may echo ``p@ss``), and a libpq value without its quotes and escapes."""
    try:
        remember_secrets(
            [f"tune.storage=postgresql://alice:{PW}%40x@h/db", "host=h sslpassword='Lk9 q\\'w3'"]
        )
        assert redact(f"no login with '{PW}@x'") == "no login with '***'"
        assert redact("bad passphrase Lk9 q'w3 for the key") == "bad passphrase *** for the key"
    finally:
        forget_secrets()


def test_an_at_sign_in_the_query_is_no_password_s():
    """Only the user info's password is checked for a bare '@': one in the query
    (``application_name=a@b``) is the driver's to read, not a refused password."""
    from mu2e_ablate.errors import StudyError
    from mu2e_ablate.studies.optuna import check_storage_url

    check_storage_url("postgresql://alice:pw@db/study?application_name=a@b")
    with pytest.raises(StudyError, match="has an '@' inside its password"):
        check_storage_url("postgresql://alice:p@w@db/study?application_name=a@b")
