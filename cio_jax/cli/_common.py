"""Helpers shared by the subcommands (the option kinds, the JSON printer and the
progress bar live in ``cio_jax.cli._options``; re-exported here for old callers)."""

from __future__ import annotations


from cio_jax.cli._options import print_json, to_jsonable  # noqa: F401  (re-exported)


def enable_x64() -> None:
    """Entry points run the estimators in float64 (the library does not decide)."""
    import jax

    jax.config.update("jax_enable_x64", True)


def load_vehicle(spec, log=None, args=None, what: str = "cio"):
    """The vehicle of a command: ``--vehicle FILE`` (or 'builtin'), else the log's
    stored config, else the built-in Rollocopter (with a note).  Returns (cfg, label)."""
    from cio_jax import model
    from cio_jax.cli._options import note

    if spec == "builtin":
        return model.default(), "built-in rollocopter"
    if spec:
        return model.load(spec), str(spec)
    if log is not None and getattr(log, "vehicle_toml", None):
        cfg = log.vehicle()
        return cfg, f"{cfg.name} (stored in the log)"
    cfg = model.default()
    if log is not None:
        from cio_jax.errors import CLIError

        n = getattr(log, "n_rotors", None)
        if n is not None and n != cfg.n_rotors:
            src = getattr(args, "log", None) or "the log"
            raise CLIError(f"{src}: the log has no vehicle config and {n} rotor column(s), but the default vehicle "
                           f"(the built-in Rollocopter) has {cfg.n_rotors}: give --vehicle (built-in: crazyflie21, "
                           f"px4_450; or your own TOML, docs/vehicle.md)")
        note(args, f"{what}: note: the log has no vehicle config; using the built-in Rollocopter (give --vehicle FILE)")
    return cfg, "built-in rollocopter"


def check_rotors(cfg, log, flag: str = "--vehicle") -> None:
    """A clear error when the vehicle's rotor count differs from the log's rotor columns."""
    from cio_jax.errors import CLIError

    r = getattr(log, "n_rotors", None)
    if r is not None and r != cfg.n_rotors:
        raise CLIError(f"{flag}: the vehicle {cfg.name!r} has {cfg.n_rotors} rotors, the log's /rotor data have "
                       f"{r} columns; give the vehicle config of the aircraft that flew this log")


def check_time(log, purpose: str) -> float:
    """The one rule on /time for every consumer of a log (``cio_jax.io._timing``): an
    interval longer than 0.5 s (the importers' max_gap_s) is a hole, refused with the
    episode and sample named.  Returns the median sample interval."""
    from cio_jax.io._timing import check_holes

    return check_holes(log, purpose)


def read_log_selected(path, sel, flag: str = "--episodes"):
    """Read a log, applying an ``EpisodeSelection`` checked against the file's size."""
    from cio_jax.io import log_info, read_log

    if sel is None:
        return read_log(path)
    n = log_info(path)["n_episodes"]
    return read_log(path, episodes=sel.resolve(n, flag))


def check_finite(name: str, x, what: str) -> None:
    """CLIError when a result is not finite (never print nan/inf as a number)."""
    import numpy as np

    from cio_jax.errors import CLIError

    a = np.asarray(x)
    bad = ~np.isfinite(a)
    if bad.any():
        idx = [int(i) for i in np.argwhere(bad)[0]]
        raise CLIError(f"{name}: {what} are not finite ({int(bad.sum())} values, first at index {idx}); "
                       "the log's values or units are probably wrong")
