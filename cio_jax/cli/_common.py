"""Helpers shared by the subcommands: the vehicle of a command, the checks of a log
before it is used, precision.  (``print_json`` is importable here too: subcommands import
it from this module.)"""

from __future__ import annotations

import numpy as np

from cio_jax.cli._printing import note, print_json
from cio_jax.errors import CLIError

__all__ = ["enable_x64", "load_vehicle", "check_rotors", "check_time", "read_log_selected", "check_finite",
           "print_json"]

# cio_jax.model and cio_jax.io are imported inside the functions: they load JAX and
# h5py, and ``cio --help`` (argument parsing) does not.


def enable_x64() -> None:
    """Run the estimators in float64 (entry points decide; the library does not)."""
    import jax

    jax.config.update("jax_enable_x64", True)


def load_vehicle(spec, log=None, args=None, what: str = "cio"):
    """The vehicle of a command: ``--vehicle FILE`` (or 'builtin'), else the log's
    stored config, else the built-in Rollocopter (with a note).

    Args:
        spec: the ``--vehicle`` value (a file, a built-in name, "builtin" or None).
        log: the log the command reads, if any.
        args: the parsed arguments (``quiet`` silences the note; ``log`` names the file).
        what: the command, for the note.

    Returns:
        ``(cfg, label)``: the ``VehicleConfig`` and where it came from.

    Raises:
        CLIError: the log has no vehicle config and another rotor count than the default.
    """
    from cio_jax import model

    if spec == "builtin":
        return model.default(), "built-in rollocopter"
    if spec:
        return model.load(spec), str(spec)
    if log is not None and getattr(log, "vehicle_toml", None):
        cfg = log.vehicle()
        return cfg, f"{cfg.name} (stored in the log)"
    cfg = model.default()
    if log is not None:
        n = getattr(log, "n_rotors", None)
        if n is not None and n != cfg.n_rotors:
            src = getattr(args, "log", None) or "the log"
            raise CLIError(f"{src}: the log has no vehicle config and {n} rotor column(s), but the default vehicle "
                           f"(the built-in Rollocopter) has {cfg.n_rotors}: give --vehicle (built-in: crazyflie21, "
                           f"px4_450; or your own TOML, docs/vehicle.md)")
        note(args, f"{what}: note: the log has no vehicle config; using the built-in Rollocopter (give --vehicle FILE)")
    return cfg, "built-in rollocopter"


def check_rotors(cfg, log, flag: str = "--vehicle") -> None:
    """Refuse a vehicle whose rotor count differs from the log's rotor columns.

    Args:
        cfg: the vehicle config.
        log: the flight log.
        flag: the option that chose the vehicle.

    Raises:
        CLIError: the counts differ.
    """
    r = getattr(log, "n_rotors", None)
    if r is not None and r != cfg.n_rotors:
        raise CLIError(f"{flag}: the vehicle {cfg.name!r} has {cfg.n_rotors} rotors, the log's /rotor data have "
                       f"{r} columns; give the vehicle config of the aircraft that flew this log")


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
    from cio_jax.io import check_holes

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
    from cio_jax.io import log_info, read_log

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
