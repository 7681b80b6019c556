"""How ``cio`` reports what ended a command: one line on stderr and an exit status.

User errors (``CioError``, an OS error, out of memory, an overflow, input that is not
UTF-8) are ``PROG: error: ...`` and exit 2; SIGINT / SIGTERM exit 130 / 143; a reader
that left a pipe exits 141 silently; anything else is a bug: one line naming where,
exit 1 (the traceback with ``CIO_TRACEBACK=1``).
"""

from __future__ import annotations

import os
import sys

from cio_jax.cli._fields import error_text
from cio_jax.cli._signals import TERM_HANDLED, Terminated, signal_exit
from cio_jax.errors import CioError
from cio_jax.files import os_error_text


def one_line(e: BaseException) -> str:
    """The first line of an exception's message, whitespace collapsed.

    Args:
        e: the exception (or a warning's message).

    Returns:
        The line (the exception's type name if it has no message).
    """
    s = str(e).strip() or type(e).__name__
    return " ".join(s.split("\n")[0].split()) if "\n" in s else s


def os_error(e: OSError) -> str:
    """An OS error as the CLI prints it: ``FILE: what`` (``cio_jax.files.os_error_text``).

    Args:
        e: the error.

    Returns:
        The text, prefixed with the file name when the error has one.
    """
    what = os_error_text(e)
    name = e.filename if e.filename is not None else ""
    return f"{name}: {what}" if name else what


def error_line(prog: str, e: CioError) -> str:
    """A library or CLI error as printed: the field replaced by its flag (``cli._fields``).

    Args:
        prog: "cio COMMAND".
        e: the error.

    Returns:
        ``PROG: error: ...`` in one line.
    """
    return f"{prog}: error: {one_line(CioError(error_text(e, prog.split()[-1])))}"


def interrupted(prog: str, e: BaseException, argv) -> int:
    """Report SIGINT (KeyboardInterrupt) or SIGTERM (``Terminated``) and exit.

    Args:
        prog: "cio" (while parsing: nothing started) or "cio COMMAND".
        e: the KeyboardInterrupt or ``Terminated``.
        argv: ``main``'s argv (None for a program run: the process ends here).

    Returns:
        130 or 143.
    """
    TERM_HANDLED.set()
    what = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted (SIGINT)"
    left = "" if prog == "cio" else "; no partial output was left"
    print(f"{prog}: {what}{left}", file=sys.stderr)
    return signal_exit(143 if isinstance(e, Terminated) else 130, argv)


def failure(prog: str, e: BaseException, argv) -> int | None:
    """Report what ended a command.

    Args:
        prog: "cio COMMAND".
        e: the exception the command raised.
        argv: ``main``'s argv (None for a program run).

    Returns:
        The exit status, or None when the exception is to propagate (SystemExit and
        the like; any bug with ``CIO_TRACEBACK`` set).
    """
    if isinstance(e, CioError):
        print(error_line(prog, e), file=sys.stderr)
        return 2
    if isinstance(e, (KeyboardInterrupt, Terminated)):
        return interrupted(prog, e, argv)
    if isinstance(e, MemoryError):
        print(f"{prog}: error: out of memory; ask for less (docs/cli.md, 'Bounds')", file=sys.stderr)
        return 2
    if isinstance(e, OverflowError):  # a value so large that the arithmetic on it overflows (e.g. a std of 1e300)
        print(f"{prog}: error: numerical overflow ({one_line(e)}): an option or input value is too large",
              file=sys.stderr)
        return 2
    if isinstance(e, UnicodeDecodeError):
        print(f"{prog}: error: an input is not UTF-8 text ({e.reason} at byte {e.start})", file=sys.stderr)
        return 2
    if isinstance(e, BrokenPipeError):  # `cio ... | head`: the reader left; not an error to report
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    if isinstance(e, OSError):
        print(f"{prog}: error: {os_error(e)}", file=sys.stderr)
        return 2
    if not isinstance(e, Exception) or os.environ.get("CIO_TRACEBACK"):
        return None
    import traceback   # (only for a bug: not on every command's start-up path)

    tb = traceback.extract_tb(e.__traceback__)  # a bug: one line by default
    where = f" at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno}" if tb else ""
    print(f"{prog}: internal error: {type(e).__name__}: {one_line(e)}{where} "
          "(a bug; please report it; CIO_TRACEBACK=1 shows the traceback)", file=sys.stderr)
    return 1
