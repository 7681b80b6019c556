"""The one table from a library error's ``field`` to the command-line flag that sets it.

The library raises ``CioError(detail, field="loss")`` and never names a flag; when
the CLI prints such an error it writes the flag instead of the field
(``--loss: detail``).  A field that no flag sets (a key of a config file, a log's
dataset) is printed as it is.  Each package keeps its entries in its own block.
"""

from __future__ import annotations

from cio_jax.cli._phrases import flags_in
from cio_jax.errors import CioError, CLIError

# field -> flag, or {command: flag} where the same field has another flag per command.
FLAGS: dict[str, str | dict[str, str]] = {
    # --- cli, pipeline (detect, evaluate, demo, encoder, vehicle)
    "terms": {"detect": "--terms"},
    "threshold": {"detect": "--threshold"},
    "threshold_off": {"detect": "--threshold-off"},
    "min_duration": {"detect": "--min-duration"},
    "wheel_weight": {"detect": "--wheel-weight"},
    "wheel_form": {"detect": "--wheel-form"},
    "highpass": {"detect": "--highpass"},
    "tau": {"detect": "--tau", "encoder": "--tau"},
    "delay_s": {"evaluate": "--delay"},
    "params": {"evaluate": "--params"},
    "estimator": {"evaluate": "--estimator"},
    "start": {"evaluate": "--start", "navigate": "--start"},
    "events": {"evaluate": "--events"},
    "when": {"evaluate": "--when"},
    "drag": {"detect": "--drag", "evaluate": "--drag"},
    "drag_mu": {"evaluate": "--drag-mu"}, "drag_mu_scale": {"evaluate": "--drag-mu-scale"},
    "drag, drag_mu, drag_mu_scale": {"evaluate": "--drag / --drag-mu / --drag-mu-scale"},

    # --- tuning (tune)
    "loss": {"tune": "--loss"}, "tune": {"tune": "--tune"}, "q_form": {"tune": "--q-form"},
    "r_form": {"tune": "--r-form"}, "validation": {"tune": "--validation"}, "steps": {"tune": "--steps"},
    "batch": {"tune": "--batch"}, "lr": {"tune": "--lr"}, "optimizer": {"tune": "--optimizer"},
    "polish": {"tune": "--polish"}, "eval_every": {"tune": "--eval-every"}, "patience": {"tune": "--patience"},
    "segment": {"tune": "--segment"}, "init": {"tune": "--init"}, "window": {"tune": "--window"},
    "attitude": {"tune": "--attitude"}, "aid": {"tune": "--aid"}, "wheel": {"tune": "--wheel"},
    "out": {"tune": "--out", "noise": "--out", "sweep": "--out"}, "out_provenance": {"tune": "--out (its provenance .json)"},
    "static": {"noise": "--static"}, "episode": {"noise": "--episode"},

    # --- io (import)
    "mapping": {"import": "--mapping"},
    "vehicle": {"import": "--vehicle"},
    # quantization (encoder)
    "ts": {"encoder": "--ts"},
    "signal": {"encoder": "--signal"},
    "inertia": {"encoder": "--inertia"},
    "gain": {"encoder": "--gain"},
    "n_sigma": {"encoder": "--n-sigma"},
    "signal / tau / ts": {"encoder": "--signal / --tau / --ts"},

    # --- sim, navigation, sweeps (simulate, navigate, sweep)
    "workers": {"sweep": "--workers"},
    "scheduler": {"sweep": "--scheduler"},
    "time_limit": {"navigate": "--time-limit"},
    "rest_s": {"navigate": "--rest"},
    "scenario": {"simulate": "--scenario"},
    "wind": {"simulate": "--wind"},
    "horizon": {"budget": "--horizon"},
    "imu": {"budget": "--imu"},

    # --- ekf, sysid (sysid)
    "com_offset": {"sysid": "--com-offset"},
    "reference_delay_s": {"sysid": "--reference-delay"},
}


def flag_for(field: str | None, command: str = "") -> str | None:
    """The flag that sets a field.

    Args:
        field: the error's field (None: no field).
        command: the subcommand ("tune"), for a field whose flag differs per command.

    Returns:
        The flag ("--loss"), or None when no flag of ``command`` sets ``field``.
    """
    f = FLAGS.get(field or "")
    if isinstance(f, dict):
        return f.get(command)
    return f


def error_text(e: CioError, command: str = "") -> str:
    """An error's message as the CLI prints it.

    Args:
        e: the library or CLI error.
        command: the subcommand that raised it.

    Returns:
        ``FLAG: detail`` when a flag sets the error's field, else ``str(e)``
        (``field: detail``, or the detail alone for an error without a field).
    """
    flag = flag_for(getattr(e, "field", None), command)
    return flags_in(f"{flag}: {e.detail}" if flag else str(e), command)



def value_error(e, command: str):
    """A library error about an option's value as the CLI prints it (``--loss truth-nll:
    detail``); the error itself when it names no value."""
    if getattr(e, "value", None) is None:
        return e
    return CLIError(f"{flag_for(e.field, command)} {e.value}: {flags_in(e.detail, command)}")
