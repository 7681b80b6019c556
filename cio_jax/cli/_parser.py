"""The argument parser of ``cio`` and of every subcommand."""

from __future__ import annotations

import argparse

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
    msg = f"subcommand {name.rstrip('_')!r} is unavailable: its module failed to import ({type(err).__name__}: {err})"

    def register(sub):
        p = sub.add_parser(name.rstrip("_"), help=f"(unavailable: {type(err).__name__}: {err})", add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)

        def run(args):
            raise CLIError(msg)

        p.set_defaults(func=run)

    return register
