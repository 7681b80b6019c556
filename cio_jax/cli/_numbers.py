"""Option kinds for numbers (argparse ``type=``): a bad value is a one-line usage error, exit 2.

    positive_float      finite number > 0            ("nan", "inf", "-1" refused)
    nonneg_float        finite number >= 0
    finite_float        any finite number
    probability         finite number in [0, 1]
    seed                integer in [0, 2**32 - 1]
    count(lo=1, hi=None)      -> a type: integer in [lo, hi]
    positive_upto(hi, why)    -> a type: finite number in (0, hi]
"""

from __future__ import annotations

import argparse
import math

from cio_jax.cli._limits import LIMITS


class OptionTypeError(argparse.ArgumentTypeError):
    """A value an option kind refuses (argparse prints it as a usage error)."""


def bad(expected: str, text) -> OptionTypeError:
    """The error for a value that is not what the option expects.

    Args:
        expected: what the option takes ("a finite number > 0").
        text: the value given.

    Returns:
        The error to raise: ``expected <expected>, got <text>``.
    """
    return OptionTypeError(f"expected {expected}, got {text!r}")


def _float(text) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise bad("a number", text) from None
    return v


def finite_float(text) -> float:
    """Any finite number."""
    v = _float(text)
    if not math.isfinite(v):
        raise bad("a finite number", text)
    return v


def positive_float(text) -> float:
    """A finite number > 0."""
    v = _float(text)
    if not (math.isfinite(v) and v > 0):
        raise bad("a finite number > 0", text)
    return v


def positive_upto(hi: float, why: str = ""):
    """An option kind for a finite number in (0, hi].

    Args:
        hi: the largest value accepted (a physical or numerical bound: a standard
            deviation that is squared, a speed, an angle).
        why: the reason for the bound, shown in the error.

    Returns:
        The argparse type.
    """
    want = f"a finite number in (0, {hi:g}]" + (f" ({why})" if why else "")

    def parse(text) -> float:
        v = _float(text)
        if not (math.isfinite(v) and 0 < v <= hi):
            raise bad(want, text)
        return v

    parse.__name__ = "positive_upto"
    return parse


def nonneg_float(text) -> float:
    """A finite number >= 0."""
    v = _float(text)
    if not (math.isfinite(v) and v >= 0):
        raise bad("a finite number >= 0", text)
    return v


def probability(text) -> float:
    """A finite number in [0, 1]."""
    v = _float(text)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise bad("a probability in [0, 1]", text)
    return v


def _int(text, expected: str) -> int:
    s = str(text).strip()
    try:
        return int(s)
    except ValueError:
        pass
    try:  # "1e3" is a fine way to write 1000; "2.5" is not an integer
        v = float(s)
    except ValueError:
        raise bad(expected, text) from None
    if not (math.isfinite(v) and v == int(v)):
        raise bad(expected, text)
    return int(v)


def seed(text) -> int:
    """An integer seed in [0, 2**32 - 1]."""
    want = f"an integer seed in [0, {LIMITS['seed_max']}]"
    v = _int(text, want)
    if not 0 <= v <= LIMITS["seed_max"]:
        raise bad(want, text)
    return v


def count(lo: int = 1, hi: int | None = None):
    """An option kind for an integer in [lo, hi].

    Args:
        lo: the smallest value accepted.
        hi: the largest, or None for no bound.

    Returns:
        The argparse type.
    """
    want = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"

    def parse(text) -> int:
        v = _int(text, want)
        if v < lo or (hi is not None and v > hi):
            raise bad(want, text)
        return v

    parse.__name__ = "count"
    return parse
