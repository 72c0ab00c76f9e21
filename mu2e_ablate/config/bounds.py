"""Bounds of config keys: what each accepts, checked by one validator, ``check_bounds``.

A schema field declares its range on itself, ``field(metadata=bounds(AtLeast(1)))``; each
bound knows its test and the text of what it accepts, so the one-line ``ConfigError`` of a
bad value (``key=value is invalid: accepted ...``) and ``docs/configuration.md`` say the
same thing.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar


class ConfigError(ValueError):
    """A configuration value is invalid; the message is one line naming key and accepted values."""


def shown(value: object, limit: int = 60) -> str:
    """``value`` as text for a one-line message: whole when short, else its start and its
    length, so a 10,000-character mistake does not become a 10,000-character line."""
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _invalid(key: str, value: str, accepted: str) -> ConfigError:
    """The one-line error of every check: ``key=value is invalid: accepted ...``."""
    return ConfigError(f"{key}={shown(value)} is invalid: accepted {accepted}")


def _require(ok: bool, key: str, accepted: str, value: Any) -> None:
    """A check that relates several fields (a field's own range is a ``Bound``)."""
    if not ok:
        raise _invalid(key, repr(value), accepted)


# ------------------------------------------------------------------ declared bounds


class Bound(ABC):
    """What one key accepts: a test of its value and the text that says what passes, which
    the error message and the configuration reference both show."""

    quoted: ClassVar[bool] = True
    """The message shows the value's repr (``'foo'``), else the text itself (a path)."""

    @property
    @abstractmethod
    def accepted(self) -> str: ...

    @abstractmethod
    def test(self, value: Any) -> bool: ...

    def check(self, key: str, value: Any) -> None:
        """Raises ``ConfigError`` naming ``key`` unless ``value`` passes."""
        if not self.test(value):
            raise _invalid(key, repr(value) if self.quoted else value, self.accepted)


def _number(x: float) -> str:
    """A bound as the texts write it: a power of ten from 1e6 as ``1e9`` (as a budget is
    written on the command line), any other whole number whole, a fraction in the shortest
    of ``%g``'s forms without its exponent's padding (``1e-06`` as ``1e-6``)."""
    if isinstance(x, float) and not x.is_integer():
        mantissa, _, exponent = f"{x:g}".partition("e")
        return mantissa + (f"e{int(exponent)}" if exponent else "")
    digits = str(int(x))
    if x >= 10**6 and x == 10 ** (len(digits) - 1):
        return f"1e{len(digits) - 1}"
    return digits


def _noted(text: str, note: str) -> str:
    return f"{text} {note}" if note else text


class Comparison(Bound):
    """A bound read as ``<what> <condition>`` (``a value`` ``> 0 [ms]``); ``ListOf`` puts its
    elements' condition after a noun of its own (``frequencies > 0 [Hz]``)."""

    what: str
    note: str
    """Appended to the condition: a unit (``[ms]``) or a gloss (``(B)``)."""

    @property
    @abstractmethod
    def condition(self) -> str: ...

    @property
    def accepted(self) -> str:
        return f"{self.what} {self.condition}"


@dataclass(frozen=True)
class AtLeast(Comparison):
    """``value >= lo``."""

    lo: int
    note: str = ""
    what: str = "an integer"

    @property
    def condition(self) -> str:
        return _noted(f">= {_number(self.lo)}", self.note)

    def test(self, value: Any) -> bool:
        return bool(value >= self.lo)


@dataclass(frozen=True)
class FiniteAtLeast(AtLeast):
    """``value >= lo`` and finite."""

    what: str = "a finite value"

    def test(self, value: Any) -> bool:
        return value >= self.lo and math.isfinite(value)


@dataclass(frozen=True)
class Above(Comparison):
    """``value > lo``."""

    lo: int
    note: str = ""
    what: str = "a value"

    @property
    def condition(self) -> str:
        return _noted(f"> {_number(self.lo)}", self.note)

    def test(self, value: Any) -> bool:
        return bool(value > self.lo)


@dataclass(frozen=True)
class FiniteAbove(Above):
    """``value > lo`` and finite."""

    what: str = "a finite value"

    def test(self, value: Any) -> bool:
        return value > self.lo and math.isfinite(value)


@dataclass(frozen=True)
class Between(Comparison):
    """``value`` in the interval from ``lo`` to ``hi``, each end closed (``[``, ``]``) or
    open (``(``, ``)``) as ``ends`` writes it; with ``or_zero``, 0 as well (a physical key
    that is either off or at least its resolution: a jitter of 1e-320 is no jitter but a
    denormal the numerics should not meet). nan and +-inf are outside every interval."""

    lo: float
    hi: float
    ends: str = "[]"
    note: str = ""
    what: str = "a value"
    or_zero: bool = False

    @property
    def condition(self) -> str:
        interval = f"{self.ends[0]}{_number(self.lo)}, {_number(self.hi)}{self.ends[1]}"
        return _noted(f"{'0 or ' if self.or_zero else ''}in {interval}", self.note)

    @property
    def accepted(self) -> str:
        if self.or_zero:  # "0 or a value in [..]", not "a value 0 or in [..]"
            return f"0 or {self.what} {self.condition.removeprefix('0 or ')}"
        return super().accepted

    def test(self, value: Any) -> bool:
        if self.or_zero and value == 0:
            return True
        above = value >= self.lo if self.ends[0] == "[" else value > self.lo
        return bool(above and (value <= self.hi if self.ends[1] == "]" else value < self.hi))


@dataclass(frozen=True)
class Finite(Bound):
    """A finite number (not nan, not +-inf)."""

    note: str = ""

    @property
    def accepted(self) -> str:
        return _noted("a finite value", self.note)

    def test(self, value: Any) -> bool:
        return math.isfinite(value)


class OneOf(Bound):
    """One of a few names."""

    def __init__(self, *choices: str) -> None:
        self.choices = choices

    @property
    def accepted(self) -> str:
        return "one of: " + ", ".join(self.choices)

    def test(self, value: Any) -> bool:
        return value in self.choices


@dataclass(frozen=True)
class ThisOption(Bound):
    """The discriminator of a group with one schema per option: ``name`` and nothing else."""

    name: str

    @property
    def accepted(self) -> str:
        return f"{self.name} for this schema"

    def test(self, value: Any) -> bool:
        return bool(value == self.name)


@dataclass(frozen=True)
class ListOf(Bound):
    """A list whose every element passes ``element``, named ``what`` (``widths``)."""

    element: Comparison
    what: str
    non_empty: bool = False

    @property
    def accepted(self) -> str:
        text = f"{self.what} {self.element.condition}"
        return f"a non-empty list of {text}" if self.non_empty else text

    def test(self, value: Any) -> bool:
        return (len(value) >= 1 or not self.non_empty) and all(self.element.test(v) for v in value)


@dataclass(frozen=True)
class ListFrom(Bound):
    """A non-empty list of names from ``names``."""

    names: tuple[str, ...]

    @property
    def accepted(self) -> str:
        return f"a non-empty list from {list(self.names)}"

    def test(self, value: Any) -> bool:
        return len(value) > 0 and all(v in self.names for v in value)


@dataclass(frozen=True)
class Distinct(Bound):
    """A list without repeats, its elements named ``what``."""

    what: str

    @property
    def accepted(self) -> str:
        return f"{self.what} without repeats"

    def test(self, value: Any) -> bool:
        return len(set(value)) == len(value)


@dataclass(frozen=True)
class Satisfies(Bound):
    """A one-off test, with its text given whole."""

    predicate: Callable[[Any], bool]
    text: str

    @property
    def accepted(self) -> str:
        return self.text

    def test(self, value: Any) -> bool:
        return bool(self.predicate(value))


NAME_MAX, PATH_MAX = 255, 4096
"""Linux's limits: bytes of one path component, and of a whole path with its NUL."""


@dataclass(frozen=True)
class FilePath(Bound):
    """A path that can name a file on Linux: no NUL, every component at most ``NAME_MAX``
    bytes and the whole less than ``PATH_MAX`` (UTF-8); else the OS would refuse it only
    when the first file is written, after the work."""

    quoted: ClassVar[bool] = False

    @property
    def accepted(self) -> str:
        return (
            f"a path without NUL whose every component is at most {NAME_MAX} bytes and whole "
            f"at most {PATH_MAX - 1} bytes (UTF-8)"
        )

    def test(self, value: Any) -> bool:
        encoded = value.encode("utf-8", "surrogateescape")
        longest = max((len(part) for part in encoded.split(b"/")), default=0)
        return b"\0" not in encoded and longest <= NAME_MAX and len(encoded) < PATH_MAX


def check_path(key: str, path: str) -> None:
    """``path`` (the value of ``key``) can name a file on Linux (``FilePath``).

    Raises:
        ConfigError: naming ``key`` and the limits.
    """
    FilePath().check(key, path)


BOUNDS = "bounds"
"""The key of a field's metadata that holds its bounds."""


def bounds(*checks: Bound) -> dict[str, tuple[Bound, ...]]:
    """A field's metadata declaring what it accepts: ``field(metadata=bounds(AtLeast(1)))``;
    several bounds are checked in the order given."""
    return {BOUNDS: checks}


def field_bounds(f: dataclasses.Field[Any]) -> tuple[Bound, ...]:
    """The bounds declared on the field ``f`` (none: only its type is checked)."""
    return tuple(f.metadata.get(BOUNDS, ()))


def discriminator(option: str) -> Any:
    """The field naming a group's option (``kind: str = discriminator("ema")``): ``option``
    by default, and only that, in its schema."""
    return field(default=option, metadata=bounds(ThisOption(option)))


def check_bounds(config: Any, section: str) -> None:
    """Check each field of the dataclass ``config`` against its declared bounds, in field
    order; ``section`` (``sim``, or empty at the top level) prefixes the key in the message.

    Raises:
        ConfigError: for the first value out of its bounds.
    """
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, Sequence) and not isinstance(value, str):
            value = list(value)  # a tuple or an OmegaConf list is shown as the list it is
        key = f"{section}.{f.name}" if section else f.name
        for bound in field_bounds(f):
            bound.check(key, value)  # first: a key whose own bounds refuse nan says so itself
        check_finite(key, value, field_bounds(f))


def _non_finite(value: Any) -> bool:
    """A float that is nan or +-inf, or a list holding one."""
    if isinstance(value, list):
        return any(_non_finite(v) for v in value)
    return isinstance(value, float) and not math.isfinite(value)


def check_finite(key: str, value: Any, declared: Sequence[Bound] = ()) -> None:
    """No key of the config takes nan or +-inf (a gain, a rate, a simulator constant): one
    line before any work, not a ``FloatingPointError`` inside the job; the message adds what
    the key's bounds accept.

    Raises:
        ConfigError: naming ``key``.
    """
    if _non_finite(value):
        also = "".join(f"; {b.accepted}" for b in declared)
        raise _invalid(key, repr(value), f"a finite number (not nan or inf){also}")


MAX_SEED = 2**32 - 1
"""Largest seed: a run's ``seed`` reaches ``np.random.seed`` (through SB3's
``set_random_seed``), which takes [0, 2**32 - 1]; the setting streams
(``mu2e_ablate.sim.seeding``) and torch take more, so this is the binding limit. Every
key holding seeds is checked against it, since any of them can become a run's ``seed``."""

SEED = Between(0, MAX_SEED, note="(2**32 - 1, numpy's seed range)", what="an integer")
"""A seed: an integer in [0, ``MAX_SEED``]."""
SEED_LIST = ListOf(SEED, "integers", non_empty=True)
"""A non-empty list of seeds."""
