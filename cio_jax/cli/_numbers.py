"""Option kinds for numbers (argparse ``type=``): a bad value is a one-line usage error, exit 2.

    positive_float      finite number > 0            ("nan", "inf", "-1" refused)
    nonneg_float        finite number >= 0
    finite_float        any finite number
    probability         finite number in [0, 1]
    positive_upto(hi, why)    -> a type: finite number in (0, hi]

The integer kinds (``seed``, ``count``) are in ``_counts``.
"""

from __future__ import annotations

import argparse
import math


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


def vector3(text) -> tuple[float, float, float]:
    """Three finite numbers, comma-separated (``WX,WY,WZ``)."""
    parts = str(text).split(",")
    try:
        v = tuple(float(x) for x in parts)
    except ValueError:
        raise bad("three comma-separated numbers (X,Y,Z)", text) from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise bad("three comma-separated finite numbers (X,Y,Z)", text)
    return v
