"""Progress bars for long work (tqdm), silenced when not wanted."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from tqdm.auto import tqdm


class _Bar:
    def __init__(self, bar: tqdm | None) -> None:
        self._bar = bar

    def update(self, n: int = 1, **postfix: Any) -> None:
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)
            self._bar.update(n)


@contextmanager
def progress_bar(total: int, desc: str, enabled: bool = True) -> Iterator[_Bar]:
    """A tqdm bar of ``total`` units (no output when ``enabled`` is False)."""
    bar = tqdm(total=total, desc=desc, dynamic_ncols=True, leave=False) if enabled else None
    try:
        yield _Bar(bar)
    finally:
        if bar is not None:
            bar.close()
