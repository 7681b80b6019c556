"""The argument parser of ``cio`` and of every subcommand, and ``Command``: what a
subcommand's parser calls (its command module, imported only once the arguments are
parsed and checked)."""

from __future__ import annotations

import argparse
import importlib

from cio_jax.errors import CLIError


class CioArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are ONE line on stderr and exit 2."""

    def error(self, message):  # noqa: D401  (argparse API)
        """Print ``PROG: error: MESSAGE (see PROG --help)`` and exit 2 (argparse's hook)."""
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def broken_subcommand(name: str, err: BaseException):
    """The ``register`` of a subcommand whose module failed to import.

    Args:
        name: the module's name in ``cio_jax.cli`` (``import_`` for ``cio import``).
        err: the import's error.

    Returns:
        A ``register(subparsers)`` adding the subcommand, listed in ``cio --help`` as
        unavailable; running it is a one-line error (never silently dropped).
    """
    msg = _unavailable(name, err)

    def register(sub):
        p = sub.add_parser(name.rstrip("_"), help=f"(unavailable: {type(err).__name__}: {err})", add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)

        def run(args):
            raise CLIError(msg)

        p.set_defaults(func=run)

    return register


def named_subcommand(argv, names) -> str | None:
    """The module (of ``names``) of the subcommand that ``argv`` names first, or None.

    Args:
        argv: the arguments after ``cio``.
        names: the subcommands' module names (``import_`` for ``cio import``).

    Returns:
        ``"tune"`` for ``cio tune ...``; None for ``cio --help`` or an unknown name.
    """
    first = argv[0] if argv else ""
    return next((m for m in names if m.rstrip("_") == first), None)


def _unavailable(name: str, err: BaseException) -> str:
    return f"subcommand {name.rstrip('_')!r} is unavailable: its module failed to import ({type(err).__name__}: {err})"


class Command:
    """``args.func`` of a subcommand: ``cio_jax.cli.<module>.<entry>(args)``, the module
    imported when the command runs (after parsing), so that parsing loads no JAX.

    Args:
        module: the command module's name in ``cio_jax.cli`` (``import_`` for ``cio import``).
        entry: the function it runs (``run``).
        check: the parse-time checks of option combinations, ``check(args)`` raising
            ``CLIError``; run by ``cio_jax.cli.main`` before the heavy imports.
    """

    def __init__(self, module: str, entry: str = "run", check=None):
        self.module, self.entry, self.check = module, entry, check

    def __call__(self, args):
        """Import the command module and run its entry (a module that fails to import: one
        ``CLIError`` line naming the import error)."""
        try:
            mod = importlib.import_module(f"cio_jax.cli.{self.module}")
        except Exception as e:
            raise CLIError(_unavailable(self.module, e)) from None
        return getattr(mod, self.entry)(args)
