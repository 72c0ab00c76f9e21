"""Secrets out of what is written or printed: the password of a storage URL.

A run's ``tune.storage`` may be an RDB URL with a password
(``postgresql://alice:PW@host/db``). It is not part of the run's identity, and it must
not reach a record, a saved config, a log line or an error message: everything that
shows a URL shows it as ``postgresql://alice:***@host/db``.
"""

from __future__ import annotations

import re
from typing import Any

_PASSWORD = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s]*):(?P<secret>[^\s]*)@")
"""``scheme://user:password@``: the user part stops at ``:``, ``/`` or ``@``; the password
runs to the last ``@`` of the URL (a password may itself hold ``:`` or ``@``)."""


def redact(text: str) -> str:
    """``text`` with the password of every URL in it replaced by ``***``."""
    return _PASSWORD.sub(lambda m: f"{m['head']}:***@", text)


def redact_tree(node: Any) -> Any:
    """A copy of a JSON-like tree (dicts, lists, scalars) with every string redacted."""
    if isinstance(node, dict):
        return {key: redact_tree(value) for key, value in node.items()}
    if isinstance(node, list | tuple):
        return [redact_tree(value) for value in node]
    return redact(node) if isinstance(node, str) else node
