"""Helpers shared by the command modules (they import JAX and the io package; the parsers
never import this module): the checks of a log before it is used, precision (the vehicle
of a command: ``_vehicle``).  ``print_json``, ``load_vehicle`` and
``check_rotors`` are importable here too."""

from __future__ import annotations

import jax
import numpy as np

from cio_jax.cli._printing import print_json
from cio_jax.cli._vehicle import check_rotors, load_vehicle
from cio_jax.errors import CLIError
from cio_jax.io import check_holes, log_info, read_log

__all__ = ["enable_x64", "load_vehicle", "check_rotors", "check_time", "read_log_selected", "check_finite",
           "print_json"]


def enable_x64() -> None:
    """Run the estimators in float64 (entry points decide; the library does not)."""
    jax.config.update("jax_enable_x64", True)


def check_time(log, purpose: str) -> float:
    """The one rule on /time for every consumer of a log (``cio_jax.io.check_holes``): an
    interval longer than 0.5 s (the importers' max_gap_s) is a hole, refused with the
    episode and sample named.

    Args:
        log: the flight log.
        purpose: what the log is used for, for the message.

    Returns:
        The median sample interval in seconds.
    """
    return check_holes(log, purpose)


def read_log_selected(path, sel, flag: str = "--episodes"):
    """Read a log, applying an ``EpisodeSelection`` checked against the file's size.

    Args:
        path: the HDF5 log.
        sel: the selection, or None for every episode.
        flag: the option named in an error.

    Returns:
        The ``FlightLog``.
    """
    if sel is None:
        return read_log(path)
    n = log_info(path)["n_episodes"]
    return read_log(path, episodes=sel.resolve(n, flag))


def check_finite(name: str, x, what: str) -> None:
    """Refuse a result that is not finite (never print nan/inf as a number).

    Args:
        name: the input named in the error.
        x: the values.
        what: what they are, for the message.

    Raises:
        CLIError: some value is not finite.
    """
    a = np.asarray(x)
    bad = ~np.isfinite(a)
    if bad.any():
        idx = [int(i) for i in np.argwhere(bad)[0]]
        raise CLIError(f"{name}: {what} are not finite ({int(bad.sum())} values, first at index {idx}); "
                       "the log's values or units are probably wrong")
