"""Fixed-point number formats and the integer operations of an exported step.

A value v is held as the integer q = round(v 2^frac) in a two's-complement word of
``bits`` bits (sign included): the format ``Q(bits, frac)`` covers
[-2^(bits-1-frac), 2^(bits-1-frac) - 2^-frac] in steps of 2^-frac. ``frac`` may exceed
``bits`` (a small coefficient keeps every bit of its word significant, as hls4ml's
``ap_fixed<W, I>`` with I < 0 does) or be negative.

The operations are those of the generated C, on numpy integer arrays (int64, or Python
integers in object arrays where a word or a product would not fit in 63 bits):
``shift_round`` (a right shift that rounds half up or truncates toward -inf, or an exact
left shift) and ``saturate`` (clamp to the word's range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

Rounding = Literal["half_up", "truncate"]
ROUNDINGS: tuple[str, ...] = ("half_up", "truncate")
"""``half_up``: floor(v / 2^s + 1/2); ``truncate``: floor(v / 2^s), what dropping bits does."""


@dataclass(frozen=True)
class QFormat:
    """A two's-complement word of ``bits`` bits with ``frac`` fraction bits."""

    bits: int
    frac: int

    @property
    def lo(self) -> int:
        return -(1 << (self.bits - 1))

    @property
    def hi(self) -> int:
        return (1 << (self.bits - 1)) - 1

    @property
    def int_bits(self) -> int:
        """Bits left of the binary point, the sign included."""
        return self.bits - self.frac

    def code(self, value: float) -> int:
        """round-half-up(value 2^frac), saturated: the word holding ``value``."""
        return min(max(math.floor(math.ldexp(value, self.frac) + 0.5), self.lo), self.hi)

    def codes(self, values: np.ndarray, dtype: Any = np.int64) -> np.ndarray:
        """``code`` of every element (float64 scaling by 2^frac is exact)."""
        scaled = np.floor(np.ldexp(np.asarray(values, dtype=np.float64), self.frac) + 0.5)
        if dtype is object:
            # Clamped as integers: float(hi) of a word over 53 bits rounds up past hi.
            flat = [min(max(int(v), self.lo), self.hi) for v in scaled.reshape(-1)]
            return np.array(flat, dtype=object).reshape(scaled.shape)
        if self.bits > 53:
            raise ValueError(f"a {self.bits}-bit word needs dtype=object")
        return np.clip(scaled, float(self.lo), float(self.hi)).astype(np.int64)

    def value(self, code: Any) -> Any:
        """The real value of a word (array or int) [the signal's unit]."""
        return np.ldexp(np.asarray(code, dtype=np.float64), -self.frac)

    def spec(self) -> dict[str, int]:
        return {"bits": self.bits, "frac": self.frac}


def int_bits_for(magnitude: float, headroom_bits: int) -> int:
    """Bits left of the binary point (sign included) for every value of magnitude up to and
    including ``magnitude``, with ``headroom_bits`` more (each doubles the range):
    floor(log2(m)) + 2 + headroom (2^k itself needs k + 2 bits), >= 1."""
    if not magnitude > 0.0:
        return 1 + headroom_bits
    return max(math.floor(math.log2(magnitude)) + 2, 1) + headroom_bits


def signal_format(magnitude: float, bits: int, headroom_bits: int) -> QFormat:
    """The format of a signal of range ``magnitude`` in a word of ``bits``."""
    return QFormat(bits, bits - int_bits_for(magnitude, headroom_bits))


def coefficient_format(value: float, bits: int) -> QFormat:
    """The format that keeps every bit of a ``bits``-bit word significant for ``value``:
    the largest ``frac`` whose rounded code still fits (0 gets ``bits - 1``)."""
    if value == 0.0:
        return QFormat(bits, bits - 1)
    frac = bits - 1 - math.ceil(math.log2(abs(value)))
    while abs(math.floor(math.ldexp(value, frac) + 0.5)) > (1 << (bits - 1)) - 1:
        frac -= 1
    return QFormat(bits, frac)


def shift_round(v: Any, shift: int, rounding: str) -> Any:
    """v / 2^shift as an integer: for ``shift`` > 0 rounded half up or truncated toward
    -inf (an arithmetic right shift), for ``shift`` <= 0 the exact v 2^-shift."""
    if shift <= 0:
        return v * (1 << -shift)
    if rounding == "half_up":
        return (v + (1 << (shift - 1))) >> shift
    return v >> shift


class AccumulatorOverflow(OverflowError):
    """A sum left its accumulator's word: the plan's binary points are wrong for its width."""


def signed_bits(value: int) -> int:
    """The width of the smallest two's-complement word holding ``value`` [bits, sign
    included]: 0 and -1 need 1, 127 and -128 need 8, 128 needs 9."""
    return (value if value >= 0 else ~value).bit_length() + 1


def saturate(v: Any, bits: int) -> Any:
    """Clamp to the range of a ``bits``-bit two's-complement word."""
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    if isinstance(v, np.ndarray):
        return np.minimum(np.maximum(v, lo), hi)
    return min(max(v, lo), hi)
