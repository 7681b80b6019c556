"""The ``cio`` command line (docs/cli.md).  Each subcommand has a parser,
``cio_jax.cli.args.<name>`` (``register(subparsers)``; no JAX, no library package), and a
command module, ``cio_jax.cli.<name>`` (``run(args)``, ``render``), imported only once the
arguments are parsed and checked (``_parser.Command``): ``--help``, a wrong option or a
missing file answer before JAX loads.  Entry points own the global JAX settings.  A user
error is one line on stderr and exit 2; SIGINT / SIGTERM remove any temporary, print one
line and exit 130 / 143 (``_signals``); an OS error during a write is one line, exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from cio_jax import _devices, _jaxcache
from cio_jax.cli._adders import restore_x64, x64_state
from cio_jax.cli._failures import failure, interrupted, one_line
from cio_jax.cli._parser import CioArgumentParser, broken_subcommand, named_subcommand
from cio_jax.cli._paths import check_paths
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


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``cio`` parser with every subcommand of ``SUBCOMMANDS``.

    Args:
        only: register this subcommand alone (its module name: ``cio tune ...`` needs no
            other parser); None: every one (``cio --help``, an unknown subcommand).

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
    for name in SUBCOMMANDS if only is None else (only,):
        try:
            register = importlib.import_module(f"cio_jax.cli.args.{name}").register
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
        named = named_subcommand(sys.argv[1:] if argv is None else argv, SUBCOMMANDS)
        args = (build_parser(named) if named else build_parser()).parse_args(argv)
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
        check_paths(args)
        check = getattr(args.func, "check", None)   # a Command's option combinations, before any import
        if check is not None:
            check(args)
        if argv is None:   # the `cio` process itself: compiled functions persist across runs,
            _jaxcache.enable()         # and the batched filters use every core
            _devices.use_cpu_cores()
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

