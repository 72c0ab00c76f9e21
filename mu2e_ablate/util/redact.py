"""Secrets out of what is written or printed: the password of a storage URL.

A run's ``tune.storage`` may be an RDB URL with a password
(``postgresql://alice:PW@host/db``, or ``...?password=PW``). It is not part of the run's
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

_PASSWORD = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s]*):(?P<secret>[^\s]*)@")
"""``scheme://user:password@``: the user part stops at ``:``, ``/`` or ``@``; the password
runs to the last ``@`` of the URL (a password may itself hold ``:`` or ``@``)."""

_QUERY = re.compile(
    r"(?P<head>[?&;](?:password|passwd|pwd|pass|secret|token)=)(?P<secret>[^&;\s'\"\],]*)",
    re.IGNORECASE,
)
"""A password in a URL's query: ``?password=PW`` (or ``&pwd=PW``), up to the next parameter,
space, quote, bracket or comma."""

MASK = "***"
MIN_KNOWN = 4
"""Shortest remembered secret replaced wherever it appears (a shorter one, only where the
patterns find it, so ``ab`` does not mask every ``ab`` of the output)."""
_SPLITTERS = re.compile(r"[,\[\]{}()'\"\\= ]")
"""Characters Hydra's grammar splits or quotes a value at: a password holding one may be
echoed in pieces, each remembered too."""

_known: set[str] = set()


def remember_secrets(texts: Iterable[str]) -> None:
    """Remember the passwords found in ``texts`` (the command line): ``redact`` replaces
    each wherever it appears later, and its pieces at Hydra's special characters."""
    for text in texts:
        for pattern in (_PASSWORD, _QUERY):
            for match in pattern.finditer(text):
                secret = match["secret"]
                for piece in (secret, *_SPLITTERS.split(secret)):
                    if len(piece) >= MIN_KNOWN and piece != MASK:
                        _known.add(piece)


def forget_secrets() -> None:
    """Forget every remembered password (the end of a command, in a long-lived process)."""
    _known.clear()


def redact(text: str) -> str:
    """``text`` with the password of every URL in it, and every remembered password,
    replaced by ``***``."""
    text = _PASSWORD.sub(lambda m: f"{m['head']}:{MASK}@", text)
    text = _QUERY.sub(lambda m: f"{m['head']}{MASK}", text)
    for secret in sorted(_known, key=len, reverse=True):
        text = text.replace(secret, MASK)
    return text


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
