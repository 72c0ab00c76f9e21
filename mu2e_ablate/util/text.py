"""Outside text inside a format that must not read it as structure: the one rule both the
report pages and the export's README use for a Markdown code span."""

from __future__ import annotations

import re


def code_span(body: str) -> str:
    """``body`` (one line already) as one CommonMark inline code span: fenced by one backtick
    more than its longest run of them, padded by a space where it starts or ends with one,
    so that no backtick of ``body`` closes it."""
    fence = "`" * (1 + max((len(run) for run in re.findall("`+", body)), default=0))
    pad = " " if body.startswith("`") or body.endswith("`") else ""
    return f"{fence}{pad}{body}{pad}{fence}"
