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
  linearly at the bin centres, and the spill keeps its ``Sampling`` so that the fit samples
  its simulated spills alike; such a sampling must be regular, of at most ``MAX_SAMPLE_MS``,
  and one for all the files of a calibration. Counts at a sampling that fills the bins
  unevenly (``UNEVEN_BINS``) are refused. Only whole bins are kept.
- one column at a stated bin width ``bin_ms``: consecutive samples are summed in groups of
  step / bin_ms, which must be a whole number.

``spills`` writes the first form: the bin start time [ms] and the spill rate per bin (in
units of the nominal rate), which ``calibrate`` reads back with its defaults.
Every refusal is a ``SpillFileError``: one line naming the file, the line and what is accepted.
Only regular files are read (a FIFO, a device or a directory is refused from its ``stat``,
without a read that could block), each to a bound: ``MAX_FILE_BYTES`` bytes, lines of
``MAX_LINE_CHARS`` characters, values of magnitude ``MAX_VALUE``, ``MAX_SPILL_BINS`` bins,
``MAX_SPILL_FILES`` files a calibration.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import stat
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mu2e_ablate.config.bounds import shown
from mu2e_ablate.errors import SpillFileError

TIME_UNITS_MS = {"ms": 1.0, "s": 1000.0, "us": 1e-3}
"""Accepted time units and their size [ms]."""
MIN_SPILL_MS = 10.0
"""Shortest spill accepted [ms]: the lowest mains harmonic needs a few periods."""
MAX_FILE_BYTES = 64 * 2**20
"""Largest spill file read [bytes]: 64 MiB, a million samples of 64 characters a line (a
43 ms Mu2e spill is 25,400 turns; a monitor at 1 MHz writes 43,000 samples)."""
MAX_LINE_CHARS = 4096
"""Longest line read [characters]: a few numbers and a comment fit many times over."""
MAX_VALUE = 1e15
"""Largest magnitude of a time or a value in a spill file: a thousand times the protons of
a Mu2e spill (~1e12 protons), a year in microseconds (3e13); beyond it sums and
differences of the samples lose the digits the binning needs."""
MAX_SPILL_BINS = 100_000
"""Most control bins per spill (10 s of 0.1 ms bins, 230 Mu2e spills of 43 ms): the fit
simulates every bin of every spill."""
MAX_COLUMN = 256
"""Highest column number read (``--time-column``, ``--value-column``)."""
MAX_SPILL_FILES = 1024
"""Most spill files one calibration reads: four times the fit's simulated batch (256
spills), whose own sampling error then dominates the fit's; 1024 spills of
``MAX_SPILL_BINS`` bins are 0.8 GB of rates."""
MIN_BIN_MS, MAX_BIN_MS = 1e-6, MIN_SPILL_MS
"""Range of a one-column file's sample width ``bin_ms`` [ms]."""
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
            not 1 <= self.time_column <= MAX_COLUMN
            or not 1 <= self.column <= MAX_COLUMN
            or (self.bin_ms is None and self.time_column == self.column)
        ):
            raise SpillFileError(
                f"columns --time-column {self.time_column}, --value-column {self.column} are "
                "invalid: "
                f"accepted two different column numbers in [1, {MAX_COLUMN}]"
            )
        if self.bin_ms is not None and not MIN_BIN_MS <= self.bin_ms <= MAX_BIN_MS:
            raise SpillFileError(
                f"--bin-ms {self.bin_ms:g} is invalid: accepted a sample width in "
                f"[{MIN_BIN_MS:g}, {MAX_BIN_MS:g}] ms (a sample of 1 ns to a whole minimal spill)"
            )

    @property
    def column(self) -> int:
        """The value column read (1-based)."""
        if self.value_column is not None:
            return self.value_column
        return 1 if self.bin_ms is not None else 2


@dataclass(frozen=True)
class Sampling:
    """A monitor's sampling coarser than the control bin, as ``read_spill`` resampled it:
    samples every ``interval_ms`` from the first, each the mean rate over the interval after
    it (a count divided by its interval; an intensity taken as the mean over its interval),
    interpolated linearly at the bin centres from the intervals' middles (counts) or starts
    (an intensity), as ``read_spill`` does."""

    interval_ms: float
    """The sampling interval [ms]."""
    quantity: str
    """``counts`` or ``rate`` (``SpillFormat.quantity``): where a sample's value sits."""

    def describe(self) -> str:
        return f"sampled every {self.interval_ms:g} ms ({self.quantity}), coarser than the bin"

    def matrix(self, n_bins: int, step_ms: float) -> np.ndarray:
        """The linear map of a rate per control bin of ``step_ms`` [ms], shape (n_bins,), to
        what ``read_spill`` gives for it recorded by this monitor: ``matrix @ rate``, shape
        (n_bins, n_bins). Each sample averages the bins it overlaps (by their overlap; the
        last one over its part inside the spill), then the samples are interpolated at the
        bin centres as the file's are."""
        w, span = self.interval_ms, n_bins * step_ms
        starts = np.arange(math.ceil(span / w - 1e-9)) * w
        edges = np.arange(n_bins + 1) * step_ms
        # overlap [ms] of sample j's interval with bin k: (samples, bins)
        overlap = np.clip(
            np.minimum(starts[:, None] + w, edges[None, 1:])
            - np.maximum(starts[:, None], edges[None, :-1]),
            0.0,
            None,
        )
        average = overlap / overlap.sum(axis=1, keepdims=True)
        positions = starts + (0.5 * w if self.quantity == "counts" else 0.0)
        centres = (np.arange(n_bins) + 0.5) * step_ms
        interpolate = np.stack(
            [np.interp(centres, positions, column) for column in np.eye(starts.size)], axis=1
        )
        return interpolate @ average


SAMPLING_TOLERANCE = 0.01
"""Relative spread of a coarse sampling's intervals accepted as regular (and between the
files of one calibration): the fit simulates one monitor's sampling for every spill."""
MAX_SAMPLE_MS = 2.0
"""Coarsest sampling interval accepted [ms]: its Nyquist frequency, 250 Hz, keeps the
first four harmonics of 60 Hz mains (five of 50 Hz) below it; coarser, the lines reach the
monitor only as aliases (measured: docs/calibration.md, the sampling rule)."""
UNEVEN_BINS = 0.1
"""Largest relative spread of the samples a control bin holds (counts only): counts summed
into bins that hold 1 or 2 (3 or 4) samples put a 100 % (33 %) modulation at the bin rate;
a sampling that divides the step, or one of 10 samples a bin or more, stays within it."""


@dataclass(frozen=True)
class MeasuredSpill:
    """One spill file, binned into control steps."""

    path: Path
    sha256: str
    rate: np.ndarray
    """Counts (or mean intensity) per control bin, shape (n_bins,)."""
    samples: int
    sampling: Sampling | None = None
    """The monitor's sampling where it is coarser than the control bin (the rate was
    resampled, and the fit samples its simulated spills alike); None: binned as recorded."""


def printable(path: Path) -> str:
    """``path`` for a one-line message: as it is when printable, else its quoted repr (a
    newline in a file's name must not split the line), shortened when long."""
    text = str(path)
    return shown(text if text.isprintable() else repr(text), 200)


def _fail(path: Path, line: int | None, what: str) -> SpillFileError:
    where = printable(path) + (f":{line}" if line is not None else "")
    return SpillFileError(f"{where}: {what}")


def _kind(mode: int) -> str:
    """What a file that is not regular is, for the message."""
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _regular(path: Path, mode: int) -> None:
    if not stat.S_ISREG(mode):
        raise _fail(path, None, f"is {_kind(mode)}: accepted a regular spill file")


def read_bounded(path: Path, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` of them.

    A FIFO, a device, a socket or a directory is refused from its ``stat``, before any
    read; the file is opened with ``O_NONBLOCK`` (so one swapped for a FIFO after the
    ``stat`` cannot block the open) and checked again on the open descriptor; at most
    ``limit + 1`` bytes are read, so a file that grew past its size is refused too.

    Raises:
        SpillFileError: naming the file and what is accepted.
    """
    try:
        _regular(path, os.stat(path).st_mode)
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise _fail(path, None, "no such file: accepted an existing spill file") from None
    except OSError as err:  # permission denied, a name too long, a loop of links, ...
        raise _fail(
            path, None, f"cannot be read ({err.strerror or err}): accepted a readable spill file"
        ) from None
    with os.fdopen(descriptor, "rb") as handle:
        info = os.fstat(handle.fileno())
        _regular(path, info.st_mode)
        if info.st_size > limit:
            raise _too_large(path, info.st_size, limit)
        data = handle.read(limit + 1)
    if len(data) > limit:
        raise _too_large(path, len(data), limit)
    return data


def _too_large(path: Path, size: int, limit: int) -> SpillFileError:
    return _fail(
        path,
        None,
        f"holds {size} bytes or more: accepted a spill file of at most {limit} bytes "
        f"({limit / 2**20:g} MiB; cut a longer record into spills)",
    )


def _rows(path: Path, text: str, min_columns: int) -> tuple[list[int], np.ndarray]:
    """(line numbers, values (rows, columns)) of the numeric lines of ``text``, ``path``'s."""
    numbers: list[int] = []
    rows: list[list[float]] = []
    width: int | None = None
    for number, raw in enumerate(text.splitlines(), start=1):
        if len(raw) > MAX_LINE_CHARS:
            raise _fail(
                path,
                number,
                f"a line of {len(raw)} characters: accepted lines of at most {MAX_LINE_CHARS}",
            )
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
        if not all(abs(v) <= MAX_VALUE for v in values):
            raise _fail(
                path,
                number,
                f"{line[:60]!r} holds a value beyond +-{MAX_VALUE:g}: accepted finite numbers "
                f"of magnitude at most {MAX_VALUE:g}",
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
    """Read one spill file (``read_bounded``) and bin it into control bins of ``step_ms``."""
    path = Path(path)
    data = read_bounded(path)
    sha256 = hashlib.sha256(data).hexdigest()
    text = data.decode(errors="replace")
    if fmt.bin_ms is not None:
        _, values = _rows(path, text, fmt.column)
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
        _check_length(path, n_bins, step_ms)
        rate = column[: n_bins * k].reshape(n_bins, k).sum(axis=1)
        return MeasuredSpill(path, sha256, rate, column.size)
    numbers, values = _rows(path, text, max(fmt.time_column, fmt.column))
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
    n_bins = math.floor(span_ms / step_ms + 1e-9)
    _check_length(path, n_bins, step_ms)  # before the bins are allocated
    index = np.floor((t_ms - t_ms[0]) / step_ms + 1e-9).astype(int)
    inside = index < n_bins
    sums = np.bincount(index[inside], weights=signal[inside], minlength=n_bins)
    hits = np.bincount(index[inside], minlength=n_bins)
    sampling = None
    if (hits > 0).all():
        if fmt.quantity == "counts" and np.ptp(hits) > UNEVEN_BINS * hits.mean():
            raise _fail(
                path,
                None,
                f"sampled every {interval:g} ms, which puts {hits.min()} to {hits.max()} "
                f"counts in a {step_ms:g} ms bin: accepted a sampling that divides the bin "
                f"({step_ms:g} ms / a whole number), one of {1 / UNEVEN_BINS:g} samples a bin "
                f"or more, or one coarser than the bin (at most {MAX_SAMPLE_MS:g} ms)",
            )
        rate = sums if fmt.quantity == "counts" else sums / hits
    else:  # sampling coarser than the bin: the rate interpolated at the bin centres
        sampling = _coarse_sampling(path, steps, interval, step_ms, fmt.quantity)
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
    return MeasuredSpill(path, sha256, rate, t_ms.size, sampling)


def _coarse_sampling(
    path: Path, steps: np.ndarray, interval: float, step_ms: float, quantity: str
) -> Sampling:
    """The ``Sampling`` of a file sampled coarser than the control bin ``step_ms`` [ms]
    (intervals ``steps``, median ``interval`` [ms]), refused unless regular and at most
    ``MAX_SAMPLE_MS``."""
    accepted = (
        f"accepted a regular sampling (every interval within {SAMPLING_TOLERANCE:.0%} of the "
        f"median) of at most {MAX_SAMPLE_MS:g} ms, or one at least as fine as the "
        f"{step_ms:g} ms bin"
    )
    if np.abs(steps - interval).max() > SAMPLING_TOLERANCE * interval:
        raise _fail(
            path,
            None,
            f"sampled at intervals of {steps.min():g} to {steps.max():g} ms, coarser than the "
            f"{step_ms:g} ms bin and irregular (the fit samples its simulated spills as the "
            f"monitor did): {accepted}",
        )
    if interval > MAX_SAMPLE_MS:
        raise _fail(
            path,
            None,
            f"sampled every {interval:g} ms: its Nyquist frequency {0.5e3 / interval:g} Hz "
            f"leaves too few mains harmonics below it: {accepted}",
        )
    return Sampling(float(interval), quantity)


def _check_length(path: Path, n_bins: int, step_ms: float) -> None:
    """A spill of ``n_bins`` control bins of ``step_ms`` is long enough to fit and short
    enough to simulate (``MIN_SPILL_MS``, ``MAX_SPILL_BINS``)."""
    if n_bins * step_ms < MIN_SPILL_MS:
        raise _fail(
            path,
            None,
            f"a spill of {n_bins * step_ms:g} ms: accepted at least {MIN_SPILL_MS:g} ms of samples",
        )
    if n_bins > MAX_SPILL_BINS:
        raise _fail(
            path,
            None,
            f"a spill of {n_bins} bins of {step_ms:g} ms: accepted at most {MAX_SPILL_BINS} "
            f"({MAX_SPILL_BINS * step_ms:g} ms; the fit simulates every bin): cut the record",
        )


def read_spills(paths: list[Path], fmt: SpillFormat, step_ms: float) -> list[MeasuredSpill]:
    """Every file, read and binned; spills of different lengths are cut to the shortest."""
    if not paths:
        raise SpillFileError("calibrate needs at least one spill file: accepted FILE...")
    if len(paths) > MAX_SPILL_FILES:
        raise SpillFileError(
            f"calibrate: {len(paths)} spill files: accepted at most {MAX_SPILL_FILES} "
            "(the fit's statistics of so many spills are already exact to its simulated batch)"
        )
    spills = [read_spill(p, fmt, step_ms) for p in paths]
    first = spills[0].sampling
    for spill in spills[1:]:
        if not _same_sampling(first, spill.sampling):
            raise _fail(
                spill.path,
                None,
                f"{_sampling_text(spill.sampling, step_ms)} where {printable(spills[0].path)} "
                f"is {_sampling_text(first, step_ms)}: accepted spill files of one sampling "
                "(the fit simulates one monitor)",
            )
    shortest = min(s.rate.size for s in spills)
    return [replace(s, rate=s.rate[:shortest]) for s in spills]


def check_harmonics_seen(
    spill: MeasuredSpill, mains_hz: float, max_harmonic: int, search: float
) -> None:
    """Refuse a coarse sampling whose Nyquist frequency is not above every candidate line
    (harmonics up to ``max_harmonic`` of ``mains_hz`` [Hz], searched +- ``search``): a line
    above it reaches the monitor only as an alias, which the fit cannot tell from noise
    (measured: a 720 Hz line of spills sampled every 1 ms was lost)."""
    if spill.sampling is None:
        return
    nyquist = 0.5e3 / spill.sampling.interval_ms
    top = mains_hz * (1.0 + search)
    if top * max_harmonic < nyquist:
        return
    harmonics = int(nyquist / top)
    raise _fail(
        spill.path,
        None,
        f"sampled every {spill.sampling.interval_ms:g} ms: its Nyquist frequency {nyquist:g} Hz "
        f"is below the candidate lines (up to {top * max_harmonic:.0f} Hz: --max-harmonic "
        f"{max_harmonic} of --mains-hz {mains_hz:g}, searched +-{search:.0%}): accepted "
        + (
            f"--max-harmonic up to {harmonics} (no line above {harmonics * mains_hz:g} Hz), or "
            if harmonics
            else ""
        )
        + f"a sampling of at most {0.5e3 / (top * max_harmonic):.3g} ms",
    )


def _same_sampling(a: Sampling | None, b: Sampling | None) -> bool:
    if a is None or b is None:
        return a is b
    return abs(a.interval_ms - b.interval_ms) <= SAMPLING_TOLERANCE * a.interval_ms


def _sampling_text(sampling: Sampling | None, step_ms: float) -> str:
    if sampling is None:
        return f"sampled at least as finely as the {step_ms:g} ms bin"
    return f"sampled every {sampling.interval_ms:g} ms"


def comment_text(text: str) -> str:
    """``text`` safe inside one comment line: every character that is not printable (a
    newline, a carriage return, YAML's other line breaks U+0085, U+2028, U+2029, a NUL, a
    lone surrogate of an undecodable file name) written as its Python escape, and ``\\`` as
    ``\\\\`` so the escapes read back unambiguously: text from outside (a file's name, a
    command line) can never end the comment and become data."""
    return "".join("\\\\" if c == "\\" else c if c.isprintable() else repr(c)[1:-1] for c in text)


def spill_text(rate: np.ndarray, step_ms: float, header: list[str]) -> str:
    """The text of a spill file: comment lines ``header``, then ``time_ms rate`` per bin."""
    lines = [f"# {comment_text(h)}" for h in header] + ["time_ms,rate"]
    lines += [f"{k * step_ms:.6f},{v:.9g}" for k, v in enumerate(np.asarray(rate, dtype=float))]
    return "\n".join(lines) + "\n"
