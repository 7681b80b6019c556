"""The one table from a library error's ``field`` to the command-line flag that sets it.

The library raises ``CioError(detail, field="loss")`` and never names a flag; when
the CLI prints such an error it writes the flag instead of the field
(``--loss: detail``).  A field that no flag sets (a key of a config file, a log's
dataset) is printed as it is.  Each package keeps its entries in its own block.
"""

from __future__ import annotations

from cio_jax.errors import CioError

# field -> flag, or {command: flag} where the same field has another flag per command.
FLAGS: dict[str, str | dict[str, str]] = {
    # --- cli, pipeline (detect, evaluate, demo, encoder, vehicle)

    # --- tuning (tune)

    # --- io (import)

    # --- sim, navigation, sweeps (simulate, navigate, sweep)
    "out": {"sweep": "--out"},
    "workers": {"sweep": "--workers"},
    "scheduler": {"sweep": "--scheduler"},
    "time_limit": {"navigate": "--time-limit"},
    "scenario": {"simulate": "--scenario"},
    "horizon": {"budget": "--horizon"},
    "imu": {"budget": "--imu"},

    # --- ekf, sysid (sysid)

}


def flag_for(field: str | None, command: str = "") -> str | None:
    """The flag that sets ``field`` in ``command``, or None."""
    f = FLAGS.get(field or "")
    if isinstance(f, dict):
        return f.get(command)
    return f


def error_text(e: CioError, command: str = "") -> str:
    """The error's message as the CLI prints it: the field replaced by its flag."""
    flag = flag_for(getattr(e, "field", None), command)
    return f"{flag}: {e.detail}" if flag else str(e)
