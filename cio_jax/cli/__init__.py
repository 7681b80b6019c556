"""The ``cio`` command line.  Each subcommand lives in its own module here and
exposes ``register(subparsers)``, which adds its parser and sets ``func``.

Entry points own the global JAX settings (precision, platform): nothing is set at
import time of the library.

The contract every subcommand keeps (docs/cli.md): options are validated before any
work (``cio_jax.cli._options``); a user error is one line on stderr and exit 2;
SIGINT / SIGTERM remove any temporary, keep an existing output intact, print one
line and exit 130 / 143 (``_signals``); an OS error during a write (disk full,
permission) is one line and exit 2, never a traceback (``_failures``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from cio_jax import _jaxcache
from cio_jax.cli._adders import restore_x64, x64_state
from cio_jax.cli._failures import failure, interrupted, one_line
from cio_jax.cli._outputs import check_paths
from cio_jax.cli._parser import CioArgumentParser, broken_subcommand
from cio_jax.cli._signals import SIGTERM_GRACE_S, Signals, Terminated

__all__ = ["main", "build_parser", "SUBCOMMANDS", "Terminated", "SIGTERM_GRACE_S"]

# Subcommand modules, in the order ``cio --help`` lists them (the data flow).
SUBCOMMANDS = (
    "vehicle",
    "simulate",
    "demo",
    "detect",
    "evaluate",
    "noise",
    "tune",
    "encoder",
    "import_",
    "sysid",
    "sweep",
    "navigate",
    "budget",
)


def build_parser() -> argparse.ArgumentParser:
    """The ``cio`` parser with every subcommand of ``SUBCOMMANDS``.

    Returns:
        The parser; a subcommand whose module fails to import is listed, and using it
        is an error (never silently dropped).
    """
    parser = CioArgumentParser(
        prog="cio",
        description="Contact Inertial Odometry for the Rollocopter: simulate, estimate, evaluate, identify. "
                    "Command-line contract: docs/cli.md.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CioArgumentParser)
    sub.required = True
    for name in SUBCOMMANDS:
        try:
            register = importlib.import_module(f"cio_jax.cli.{name}").register
        except Exception as e:
            register = broken_subcommand(name, e)
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cio`` (``argv`` None: the process's own arguments, as a program).

    Args:
        argv: the arguments after ``cio``; given (tests, scripts), signals end the call
            with its exit status instead of the process.

    Returns:
        The exit status: 0, 2 (a user error), 1 (a bug), 130 / 143 (SIGINT / SIGTERM),
        141 (the reader of stdout left).
    """
    signals = Signals(argv)
    signals.install()
    try:
        args = build_parser().parse_args(argv)
    except (KeyboardInterrupt, Terminated) as e:  # while the subcommands import: nothing started yet
        signals.restore()
        return interrupted("cio", e, argv)
    except SystemExit as e:  # usage errors return 2 (one line already printed); --help still exits
        signals.restore()
        if e.code in (0, None):
            raise
        return int(e.code) if isinstance(e.code, int) else 2
    prog = f"cio {args.command}"
    old_show, filters_before, x64_before = warnings.showwarning, warnings.filters[:], x64_state()

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {one_line(message)}", file=sys.stderr)

    warnings.showwarning = show
    try:
        if argv is None:   # the `cio` process itself: compiled functions persist across runs
            _jaxcache.enable()
        check_paths(args)
        rc = args.func(args)
    except BaseException as e:
        code = failure(prog, e, argv)
        if code is None:
            raise
        return code
    finally:
        warnings.showwarning = old_show
        restore_x64(x64_before)
        warnings.filters[:] = filters_before
        signals.restore()
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
