"""Secrets out of what is written or printed: the password of a storage URL, and every
connection parameter that holds a secret.

A run's ``tune.storage`` may be an RDB URL with a password
(``postgresql://alice:PW@host/db``, or ``...?password=PW``, ``?sslpassword=PW``, or a
libpq ``host=h password=PW`` text in a driver's message). It is not part of the run's
identity, and it must not reach a record, a saved config, a log line or an error message:
everything that shows a URL shows it as ``postgresql://alice:***@host/db``.

``redact`` is the one function that does it, at the three places everything passes:

- every file the project writes goes through ``util.atomic`` (``write_text_atomic``,
  ``write_files_atomic``), which redacts the text;
- every message goes through ``sys.stdout`` / ``sys.stderr``, which ``redacted_output``
  wraps for the whole command (``cli.main``) and for each Hydra job (``experiment.app``):
  Hydra's own ``Error executing job with overrides: [...]`` line and tracebacks included;
- the overrides handed to Hydra's launcher (``experiment.app.launch``) are redacted, so its
  bookkeeping (``multirun.yaml``, a job's config) never holds the password: no job reads
  ``tune.storage`` (only ``optuna``, in the command's own process, opens the storage).

A password seen on the command line (``remember_secrets``) is also replaced wherever it
appears later, whatever quoting or parsing a message gave the URL around it.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any, TextIO
from urllib.parse import unquote

_PASSWORD = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s]*):(?P<secret>[^\s]*)@")
"""``scheme://user:password@``: the user part stops at ``:``, ``/`` or ``@``; the password
runs to the last ``@`` of the URL (a password may itself hold ``:``, ``/``, ``?``, ``#``,
quotes or ``@``: masking up to the last ``@`` hides it whatever it holds)."""

# Secrets by kind, not by a list of names: a key is secret when its name says what it holds.
# Checked against every keyword of libpq's "Parameter Key Words" (PostgreSQL 18 docs, 32.1.2,
# tests/test_secrets.py). What counts, and why:
# - a password or secret value: password, sslpassword (the client key's passphrase),
#   oauth_client_secret -- the three libpq marks as secret itself (PQconndefaults' dispchar
#   '*') -- and the generic names of other drivers (passwd, pwd, pass, *_password, *_token);
# - key material: scram_client_key, scram_server_key (SCRAM keys that authenticate as the
#   user without the password; libpq marks them 'D', a debug option, yet they are secrets);
# - the path of a file holding secrets: passfile (passwords), sslkey (the client's private
#   key), sslkeylogfile (where TLS session keys are written). A path is not the secret, but a
#   shared log or record that points at it says where to look; nothing reads it back.
# Certificates (sslcert, sslrootcert, sslcrl) are public, and host, port, dbname, user stay:
# they are what a message needs to say which storage failed.
_SECRET_KINDS = r"password|passwd|pwd|pass|passfile|secret|token"
SECRET_KEY = re.compile(
    rf"(?:[a-z0-9]+_)*(?:ssl)?(?:{_SECRET_KINDS})|(?:[a-z0-9]+_)+key|sslkey(?:logfile)?",
    re.IGNORECASE,
)
"""The name of a connection parameter whose value is a secret (see the comment above): the
patterns below take it as a whole key, before its ``=``. A bare ``key`` is not one:
``key=value`` is how every message names an override."""

_QUERY = re.compile(
    rf"(?P<head>[?&;](?:{SECRET_KEY.pattern})=)(?P<secret>[^&;\s'\"\],]*)", re.IGNORECASE
)
"""A secret in a URL's query: ``?password=PW`` (or ``&sslpassword=PW``), up to the next
parameter, space, quote, bracket or comma."""

_CONNINFO = re.compile(
    rf"(?<![^\s'\"(\[{{,])(?P<head>(?:{SECRET_KEY.pattern})\s*=\s*)"
    r"(?P<secret>'(?:[^'\\]|\\.)*'?|[^\s'\"]+)",
    re.IGNORECASE,
)
"""A secret in libpq's keyword=value form (``host=h password=PW``): a keyword at the start
of the text or after a space, quote, bracket, brace or comma, spaces around ``=`` allowed, its
value single-quoted (backslash escapes inside) or up to the next space or quote. A key
after ``.`` (``tune.storage=``) or inside a word is no keyword."""

_HINT = re.compile(rf"(?:{_SECRET_KINDS}|key)\w*\s*=")
"""What every text a secret parameter is in holds once lower-cased: searched first, so the
two patterns above (slow, case-insensitive, at every character) run only on such texts."""

MASK = "***"
MIN_KNOWN = 4
"""Shortest remembered secret replaced wherever it appears (a shorter one, only where the
patterns find it, so ``ab`` does not mask every ``ab`` of the output)."""
_SPLITTERS = re.compile(r"[,\[\]{}()'\"\\= ]")
"""Characters Hydra's grammar splits or quotes a value at: a password holding one may be
echoed in pieces, each remembered too."""

_known: set[str] = set()


def _spellings(secret: str) -> set[str]:
    """The forms a secret may be shown in later: as given, without the quotes of libpq's
    ``key='value'`` (its ``\\'`` unescaped), and percent-decoded (``p%40ss``: the driver
    reads and may echo ``p@ss``)."""
    forms = {secret}
    if secret.startswith("'"):
        forms.add(re.sub(r"\\(.)", r"\1", secret[1:].removesuffix("'")))
    forms |= {unquote(form) for form in forms}
    return forms


def remember_secrets(texts: Iterable[str]) -> None:
    """Remember the secrets found in ``texts`` (the command line): ``redact`` replaces
    each wherever it appears later (``_spellings``), and its pieces at Hydra's special
    characters."""
    for text in texts:
        for pattern in (_PASSWORD, _QUERY, _CONNINFO):
            for match in pattern.finditer(text):
                for secret in _spellings(match["secret"]):
                    for piece in (secret, *_SPLITTERS.split(secret)):
                        if len(piece) >= MIN_KNOWN and piece != MASK:
                            _known.add(piece)


def forget_secrets() -> None:
    """Forget every remembered password (the end of a command, in a long-lived process)."""
    _known.clear()


def redact(text: str) -> str:
    """``text`` with the password of every URL in it, the value of every secret connection
    parameter (``SECRET_KEY``; in a URL's query or libpq's ``key=value`` form) and every
    remembered secret replaced by ``***``."""
    text = _PASSWORD.sub(lambda m: f"{m['head']}:{MASK}@", text)
    if _HINT.search(text.lower()):
        text = _QUERY.sub(lambda m: f"{m['head']}{MASK}", text)
        text = _CONNINFO.sub(lambda m: f"{m['head']}{MASK}", text)
    for secret in sorted(_known, key=len, reverse=True):
        text = text.replace(secret, MASK)
    return text


def url_password(url: str) -> str | None:
    """The password of ``url``'s user info as ``redact`` masks it (from the user's ``:`` to
    the URL's last ``@``), None without one."""
    match = _PASSWORD.match(url)
    return match["secret"] if match else None


def redact_tree(node: Any) -> Any:
    """A copy of a JSON-like tree (dicts, lists, scalars) with every string redacted."""
    if isinstance(node, dict):
        return {key: redact_tree(value) for key, value in node.items()}
    if isinstance(node, list | tuple):
        return [redact_tree(value) for value in node]
    return redact(node) if isinstance(node, str) else node


class RedactingStream:
    """A text stream that writes ``redact(text)`` to the stream it wraps; everything else
    (``flush``, ``fileno``, ``isatty``, ``encoding``) is the wrapped stream's."""

    def __init__(self, stream: TextIO) -> None:
        self.wrapped = stream

    def write(self, text: str) -> int:
        self.wrapped.write(redact(text))
        return len(text)

    def writelines(self, lines: Iterable[str]) -> None:
        for line in lines:
            self.write(line)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.wrapped, name)


@contextmanager
def redacted_output() -> Iterator[None]:
    """``sys.stdout`` and ``sys.stderr`` redacted for the block (nested blocks wrap once);
    the streams of before put back afterwards."""
    saved = sys.stdout, sys.stderr
    if not isinstance(sys.stdout, RedactingStream):
        sys.stdout = RedactingStream(sys.stdout)
    if not isinstance(sys.stderr, RedactingStream):
        sys.stderr = RedactingStream(sys.stderr)
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved
