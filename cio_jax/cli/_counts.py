"""Integer option kinds (argparse ``type=``): a bad value is a one-line usage error, exit 2.

    seed                      integer in [0, 2**32 - 1]
    count(lo=1, hi=None)      -> a type: integer in [lo, hi]

``1e3`` is a fine way to write 1000; ``2.5`` is not an integer.
"""

from __future__ import annotations

import math

from cio_jax.cli._limits import LIMITS
from cio_jax.cli._numbers import bad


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
