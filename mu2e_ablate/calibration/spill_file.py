"""Spill files: what ``calibrate`` reads and ``spills`` writes.

A spill file is plain text or CSV, one sample per line, fields separated by commas or
whitespace; lines starting with ``#`` are comments, and a first line of names (``time,counts``)
is a header. Two forms:

- two or more columns: a time and a count (protons per pulse, monitor counts) or an
  intensity, at any sampling; ``time_column`` and ``value_column`` (1-based) choose them and
  ``time_unit`` says what the times are in. Counts are summed into the control bins (0.1 ms
  by default), bin k holding the samples at times in [t0 + k dt, t0 + (k+1) dt) from the first
  sample's time t0; an intensity is averaged there. Sampling coarser than the bin (no sample
  in some bin) is resampled: the rate (counts per interval, or the intensity) interpolated
  linearly at the bin centres. Only whole bins are kept.
- one column at a stated bin width ``bin_ms``: consecutive samples are summed in groups of
  step / bin_ms, which must be a whole number.

``spills`` writes the first form: the bin start time [ms] and the spill rate per bin (in
units of the nominal rate), which ``calibrate`` reads back with its defaults.
Every refusal is a ``SpillFileError``: one line naming the file, the line and what is accepted.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mu2e_ablate.errors import SpillFileError

TIME_UNITS_MS = {"ms": 1.0, "s": 1000.0, "us": 1e-3}
"""Accepted time units and their size [ms]."""
MIN_SPILL_MS = 10.0
"""Shortest spill accepted [ms]: the lowest mains harmonic needs a few periods."""
_SEPARATOR = re.compile(r"[,;\s]+")


@dataclass(frozen=True)
class SpillFormat:
    """How to read a spill file (see the module docstring)."""

    time_unit: str = "ms"
    time_column: int = 1
    value_column: int | None = None
    """The column of counts or intensity; None: 2 in a two-column file, 1 with ``bin_ms``."""
    quantity: str = "counts"
    """``counts`` (summed into a bin) or ``rate`` (an intensity, averaged in a bin)."""
    bin_ms: float | None = None
    """One-column files: the width of each sample's bin [ms]; None: two-column files."""

    def __post_init__(self) -> None:
        if self.time_unit not in TIME_UNITS_MS:
            raise SpillFileError(
                f"time unit {self.time_unit!r} is invalid: accepted {', '.join(TIME_UNITS_MS)}"
            )
        if self.quantity not in ("counts", "rate"):
            raise SpillFileError(f"quantity {self.quantity!r} is invalid: accepted counts, rate")
        if (
            self.time_column < 1
            or self.column < 1
            or (self.bin_ms is None and self.time_column == self.column)
        ):
            raise SpillFileError(
                f"columns time={self.time_column}, value={self.column} are invalid: "
                "accepted two different column numbers from 1"
            )
        if self.bin_ms is not None and not (math.isfinite(self.bin_ms) and self.bin_ms > 0):
            raise SpillFileError(f"bin width {self.bin_ms} ms is invalid: accepted a width > 0")

    @property
    def column(self) -> int:
        """The value column read (1-based)."""
        if self.value_column is not None:
            return self.value_column
        return 1 if self.bin_ms is not None else 2


@dataclass(frozen=True)
class MeasuredSpill:
    """One spill file, binned into control steps."""

    path: Path
    sha256: str
    rate: np.ndarray
    """Counts (or mean intensity) per control bin, shape (n_bins,)."""
    samples: int


def sha256_of(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _fail(path: Path, line: int | None, what: str) -> SpillFileError:
    where = f"{path}:{line}" if line is not None else f"{path}"
    return SpillFileError(f"{where}: {what}")


def _rows(path: Path, min_columns: int) -> tuple[list[int], np.ndarray]:
    """(line numbers, values (rows, columns)) of the numeric lines of ``path``."""
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        raise _fail(path, None, "no such file: accepted an existing spill file") from None
    except IsADirectoryError:
        raise _fail(path, None, "is a directory: accepted a spill file") from None
    numbers: list[int] = []
    rows: list[list[float]] = []
    width: int | None = None
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f for f in _SEPARATOR.split(line) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not rows and all(_is_name(f) for f in fields):
                continue  # a header of column names
            bad = next(f for f in fields if not _is_number(f))
            raise _fail(
                path,
                number,
                f"{bad[:40]!r} is not a number: accepted numbers separated by commas or spaces",
            ) from None
        if not all(math.isfinite(v) for v in values):
            raise _fail(
                path, number, f"{line[:60]!r} holds a non-finite value: accepted finite numbers"
            )
        if width is None:
            width = len(values)
            if width < min_columns:
                raise _fail(
                    path,
                    number,
                    f"{width} column(s): accepted at least {min_columns} (the columns read: "
                    "--time-column, --value-column; one column needs --bin-ms)",
                )
        elif len(values) != width:
            raise _fail(
                path,
                number,
                f"{len(values)} columns where line {numbers[0]} has {width}: accepted the same number on every line",
            )
        numbers.append(number)
        rows.append(values)
    if not rows:
        raise _fail(
            path, None, "holds no samples: accepted lines of numbers (# comments, a header)"
        )
    return numbers, np.asarray(rows, dtype=float)


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def _is_name(field: str) -> bool:
    return bool(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_ .\[\]()/%-]*", field))


def read_spill(path: Path, fmt: SpillFormat, step_ms: float) -> MeasuredSpill:
    """Read one spill file and bin it into control bins of ``step_ms``."""
    path = Path(path)
    if fmt.bin_ms is not None:
        _, values = _rows(path, fmt.column)
        column = values[:, fmt.column - 1]
        group = step_ms / fmt.bin_ms
        if abs(group - round(group)) > 1e-6 * max(group, 1.0) or round(group) < 1:
            raise _fail(
                path,
                None,
                f"bin width {fmt.bin_ms:g} ms does not divide the control step {step_ms:g} ms: "
                f"accepted {step_ms:g} ms divided by a whole number (e.g. {step_ms / 2:g}, {step_ms / 10:g})",
            )
        k = int(round(group))
        n_bins = column.size // k
        _check_length(path, n_bins * step_ms)
        rate = column[: n_bins * k].reshape(n_bins, k).sum(axis=1)
        return MeasuredSpill(path, sha256_of(path), rate, column.size)
    numbers, values = _rows(path, max(fmt.time_column, fmt.column))
    t_ms = values[:, fmt.time_column - 1] * TIME_UNITS_MS[fmt.time_unit]
    signal = values[:, fmt.column - 1]
    steps = np.diff(t_ms)
    if steps.size and not (steps > 0).all():
        i = int(np.argmax(~(steps > 0)))
        raise _fail(
            path,
            numbers[i + 1],
            f"time {values[i + 1, fmt.time_column - 1]:g} does not increase (the line before has "
            f"{values[i, fmt.time_column - 1]:g}): accepted strictly increasing times",
        )
    if t_ms.size < 2:
        raise _fail(path, numbers[0], "one sample: accepted a spill of samples at increasing times")
    interval = float(np.median(steps))
    span_ms = t_ms[-1] - t_ms[0] + interval  # each sample stands for the interval after it
    n_bins = int(math.floor(span_ms / step_ms + 1e-9))
    _check_length(path, n_bins * step_ms)
    index = np.floor((t_ms - t_ms[0]) / step_ms + 1e-9).astype(int)
    inside = index < n_bins
    sums = np.bincount(index[inside], weights=signal[inside], minlength=n_bins)
    hits = np.bincount(index[inside], minlength=n_bins)
    if (hits > 0).all():
        rate = sums if fmt.quantity == "counts" else sums / hits
    else:  # sampling coarser than the bin: the rate interpolated at the bin centres
        widths = np.append(steps, interval)
        if fmt.quantity == "counts":  # a count covers [t, t + width): its rate sits mid-way
            sample_ms, per_ms = t_ms + 0.5 * widths, signal / widths
        else:
            sample_ms, per_ms = t_ms, signal
        centres = t_ms[0] + (np.arange(n_bins) + 0.5) * step_ms
        rate = np.interp(centres, sample_ms, per_ms)
    if not rate.sum() > 0:
        raise _fail(
            path,
            None,
            "holds no positive spill (its bins sum to <= 0): accepted counts or an intensity > 0",
        )
    return MeasuredSpill(path, sha256_of(path), rate, t_ms.size)


def _check_length(path: Path, spill_ms: float) -> None:
    if spill_ms < MIN_SPILL_MS:
        raise _fail(
            path,
            None,
            f"a spill of {spill_ms:g} ms: accepted at least {MIN_SPILL_MS:g} ms of samples",
        )


def read_spills(paths: list[Path], fmt: SpillFormat, step_ms: float) -> list[MeasuredSpill]:
    """Every file, read and binned; spills of different lengths are cut to the shortest."""
    if not paths:
        raise SpillFileError("calibrate needs at least one spill file: accepted FILE...")
    spills = [read_spill(p, fmt, step_ms) for p in paths]
    shortest = min(s.rate.size for s in spills)
    return [MeasuredSpill(s.path, s.sha256, s.rate[:shortest], s.samples) for s in spills]


def spill_text(rate: np.ndarray, step_ms: float, header: list[str]) -> str:
    """The text of a spill file: comment lines ``header``, then ``time_ms rate`` per bin."""
    lines = [f"# {h}" for h in header] + ["time_ms,rate"]
    lines += [f"{k * step_ms:.6f},{v:.9g}" for k, v in enumerate(np.asarray(rate, dtype=float))]
    return "\n".join(lines) + "\n"
