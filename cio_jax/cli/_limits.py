"""The bounds on what one command may ask for, and the cross-option rules.

``LIMITS`` holds the sane bounds (refused beyond, unless ``--force`` where the help
says so; docs/cli.md, "Bounds"); ``check_budget`` and ``check_disk`` refuse a request
beyond the machine's memory or free disk space before any work starts.
"""

from __future__ import annotations

import os
from pathlib import Path

from cio_jax.errors import CLIError
from cio_jax.files import available_memory, human_bytes

# Sane bounds on requests (refused beyond, unless --force where the help says so).
LIMITS = {
    "memory_fraction": 0.5,     # of the currently available RAM, for one allocation estimate
    "rate_hz": 1e5,             # import --rate: no IMU log is sampled faster than 100 kHz
    "episodes": 10**7,          # episodes one command simulates
    "seed_max": 2**32 - 1,      # numpy SeedSequence / JAX PRNGKey take 32-bit seeds losslessly
}

TS_OVER_TAU = (1e-5, 20.0)   # a first-order discrete filter with T_s/tau outside degenerates


def check_time_constant(flag: str, tau: float | None, ts: float, ts_what: str = "the sample time") -> None:
    """The one rule for filter time constants (``--tau``, ``--highpass``).

    Args:
        flag: the option that set ``tau`` (named in the error).
        tau: the time constant in seconds; None skips the check.
        ts: the sample time in seconds.
        ts_what: what ``ts`` is, for the message.

    Raises:
        CLIError: T_s/tau is outside [1e-5, 20] (the discrete filter degenerates:
            all-pass or frozen).
    """
    if tau is None:
        return
    lo, hi = TS_OVER_TAU
    r = ts / tau
    if not lo <= r <= hi:
        raise CLIError(f"{flag}: T_s/tau = {r:.3g} ({ts_what} {ts:g} s, tau {tau:g} s) is outside [{lo:g}, {hi:g}] "
                       "(the discrete filter degenerates)")


def check_less(flag_a: str, a, flag_b: str, b) -> None:
    """A cross-option rule: ``a`` < ``b`` when both are given.

    Args:
        flag_a: the option of ``a`` (named in the error).
        a: its value, or None.
        flag_b: the option of ``b``.
        b: its value, or None.

    Raises:
        CLIError: both are given and ``a`` is not less than ``b``.
    """
    if a is not None and b is not None and not a < b:
        raise CLIError(f"{flag_a}: expected less than {flag_b} = {b:g}, got {a:g}")


def check_budget(nbytes: float, what: str, args=None, flag: str | None = None) -> None:
    """Refuse an allocation beyond half the available RAM (``--force`` overrides).

    Args:
        nbytes: the estimated size of the allocation.
        what: what is allocated, for the message.
        args: the parsed arguments (their ``force``, if the subcommand has it).
        flag: the option that asked for it, named in the error if given.

    Raises:
        CLIError: ``nbytes`` is beyond the bound and ``--force`` was not given.
    """
    cap = LIMITS["memory_fraction"] * available_memory()
    if nbytes > cap and not getattr(args, "force", False):
        hint = " (or --force)" if args is not None and hasattr(args, "force") else ""
        raise CLIError(f"{flag + ': ' if flag else ''}{what} needs about {human_bytes(nbytes)} of memory, more than "
                       f"{human_bytes(cap)} (half the available RAM); ask for less{hint}")


def check_disk(path, nbytes: float, what: str, flag: str = "--out") -> None:
    """Refuse a write beyond the free space of ``path``'s file system.

    Args:
        path: the file to be written.
        nbytes: the estimated size of the write.
        what: what is written, for the message.
        flag: the option that names ``path``.

    Raises:
        CLIError: ``nbytes`` is more than the free space.
    """
    d = Path(path).parent if str(Path(path).parent) else Path(".")
    try:
        st = os.statvfs(d)
    except OSError:
        return
    free = st.f_bavail * st.f_frsize
    if nbytes > free:
        raise CLIError(f"{flag}: {what} would write about {human_bytes(nbytes)}; {str(d)!r} has {human_bytes(free)} free")
