"""The paper's experiments in simulation and the small-contact study
(``cio_jax.sweeps.paper_experiments``): writes OUTDIR/results.json and the figures,
and prints the results.

Usage: python benchmarks/paper_experiments.py OUTDIR [--logs DIR] [--episodes N] [--skip-study]

DIR holds ``table2.h5``, ``table3.h5`` and ``rolling-box.h5`` (``cio simulate
--scenario table2 --out DIR/table2.h5`` etc., docs/sweeps.md).
"""

from __future__ import annotations

import argparse
import sys

import jax

from cio_jax.jsonio import to_json
from cio_jax.sweeps.paper_experiments import run_paper_experiments


def main(argv=None) -> int:
    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser(description="The paper's experiments in simulation and the small-contact study.")
    ap.add_argument("outdir")
    ap.add_argument("--logs", default=None, help="directory with table2.h5, table3.h5, rolling-box.h5")
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--skip-study", action="store_true")
    args = ap.parse_args(argv)
    res = run_paper_experiments(args.outdir, args.logs, episodes=args.episodes, skip_study=args.skip_study)
    print(to_json(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
