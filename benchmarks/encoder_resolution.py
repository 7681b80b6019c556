"""The encoder quantisation-noise theory against Monte Carlo
(``cio_jax.sweeps.encoder_resolution``): prints the validation and breakdown tables.

Usage: python benchmarks/encoder_resolution.py [--json FILE] [--quick]
"""

from __future__ import annotations

import argparse
import sys

import jax

from cio_jax.files import write_text_atomic
from cio_jax.jsonio import to_json
from cio_jax.sweeps.encoder_resolution import encoder_resolution_study, format_tables


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/encoder_resolution.py",
                                description="Monte-Carlo sweep of the encoder quantisation-noise theory.")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--quick", action="store_true", help="smaller Monte-Carlo sizes")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)   # the driver owns precision
    out = encoder_resolution_study(quick=a.quick)
    sys.stdout.write(format_tables(out))
    if a.json:
        write_text_atomic(a.json, to_json(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
