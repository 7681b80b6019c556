"""The ``cio`` command line.  Each subcommand lives in its own module here and
exposes ``register(subparsers)``, which adds its parser and sets ``func``.

Entry points own the global JAX settings (precision, platform): nothing is set at
import time of the library.
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
)


from cio_jax.errors import CioError, CLIError  # noqa: F401  (re-exported for subcommands)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cio",
        description="Contact Inertial Odometry for the Rollocopter: simulate, estimate, evaluate, identify.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"cio_jax.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"cio_jax.cli.{name}":
                continue  # subcommand not built in this checkout
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except (CioError, FileNotFoundError) as e:
        print(f"cio: error: {e}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
