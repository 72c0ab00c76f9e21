"""Progress of long work: a tqdm bar on a terminal, a plain line every few seconds in a log.

A captured log (no TTY) gets neither carriage returns nor hundreds of updates: one line
``desc: n/total (p %) k=v ... [elapsed s]`` at most every ``LOG_INTERVAL_S`` seconds, and
one at the end.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO

from tqdm.auto import tqdm

LOG_INTERVAL_S = 5.0
"""Seconds between two progress lines in a log."""


class Progress:
    """Counts units of work and shows them (see module docstring); ``enabled=False``: silent."""

    def __init__(
        self,
        total: int,
        desc: str,
        enabled: bool = True,
        stream: TextIO | None = None,
        interval_s: float = LOG_INTERVAL_S,
    ) -> None:
        self.total, self.desc, self.enabled = total, desc, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.n = 0
        self.postfix: dict[str, Any] = {}
        self._started = time.monotonic()
        self._last_line = -float("inf")
        self._bar = None
        if enabled and self.stream.isatty():
            self._bar = tqdm(
                total=total, desc=desc, dynamic_ncols=True, leave=False, file=self.stream
            )

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Add ``n`` units of work done; ``postfix`` (name=value) is shown beside the count."""
        self.set(self.n + n, **postfix)

    def set(self, n: int, **postfix: Any) -> None:
        """Set the count of units done to ``n`` (a total that proves short grows with it:
        PPO, say, finishes its last rollout past the budget)."""
        self.total = max(self.total, n)
        self.postfix.update(postfix)
        if self._bar is not None:
            self._bar.total = self.total
            if postfix:
                self._bar.set_postfix(self.postfix, refresh=False)
            self._bar.update(n - self.n)
        self.n = n
        if (
            self._bar is None
            and self.enabled
            and time.monotonic() - self._last_line >= self.interval_s
        ):
            self._line()

    def _line(self) -> None:
        self._last_line = time.monotonic()
        share = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        extra = "".join(f" {k}={v}" for k, v in self.postfix.items())
        elapsed = time.monotonic() - self._started
        print(
            f"{self.desc}: {self.n}/{self.total}{share}{extra} [{elapsed:.0f} s]",
            file=self.stream,
            flush=True,
        )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled and self.n:
            self._line()


@contextmanager
def progress_bar(total: int, desc: str, enabled: bool = True) -> Iterator[Progress]:
    """A ``Progress`` of ``total`` units, closed on exit."""
    bar = Progress(total, desc, enabled)
    try:
        yield bar
    finally:
        bar.close()
