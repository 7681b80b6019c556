"""What a command prints and writes: the one JSON printer, metrics as text, notes,
atomic text files."""

from __future__ import annotations

import sys

from cio_jax import files
from cio_jax.errors import CLIError, WriteError
from cio_jax.jsonio import to_json, undefined_reason


def print_json(obj, reasons: dict | None = None) -> None:
    """The one JSON printer (every subcommand's ``--json``): indent 2, numpy scalars and
    arrays as numbers and lists, NaN/inf as ``null``, explained under ``null_reasons``.

    Args:
        obj: the result.
        reasons: ``{key: reason}``, a better reason than "not a number" for a key.
    """
    sys.stdout.write(to_json(obj, indent=2, reasons=dict(reasons or {})))
    sys.stdout.write("\n")
    sys.stdout.flush()


def fmt_metric(v, spec: str = ".4g", reason: str = "undefined") -> str:
    """Format a metric.

    Args:
        v: the value (None, non-finite or ``Undefined`` when undefined).
        spec: the format spec of a defined value.
        reason: the reason shown for None or a non-finite value.

    Returns:
        The formatted value, or ``n/a (reason)``.
    """
    why = undefined_reason(v, reason)
    return format(v, spec) if why is None else f"n/a ({why})"


def note(args, msg: str) -> None:
    """A one-line note on stderr (silenced by --quiet).

    Args:
        args: the parsed arguments (their ``quiet``).
        msg: the line.
    """
    if not getattr(args, "quiet", False):
        print(msg, file=sys.stderr)


def write_text_atomic(path, text: str, flag: str = "--out") -> None:
    """Write a text file atomically through ``cio_jax.files`` (hidden temporary beside
    it, then a rename; umask permissions).

    Args:
        path: the file.
        text: its content.
        flag: the option that names ``path``.

    Raises:
        CLIError: an OS error, in one line naming the flag.
    """
    try:
        files.write_text_atomic(path, text)
    except WriteError as e:
        raise CLIError(f"{flag}: {e}") from None
