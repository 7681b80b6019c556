"""The vehicle of a command (``--vehicle``, else the log's, else the built-in one) and
the check that it matches the log's rotors."""

from __future__ import annotations

from cio_jax import model
from cio_jax.cli._printing import note
from cio_jax.errors import CLIError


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
