"""``cio sweep``: a Monte-Carlo sweep from a TOML spec (docs/sweeps.md)."""

from __future__ import annotations

from cio_jax.cli._adders import add_json, add_quiet
from cio_jax.cli._counts import count
from cio_jax.cli._inputs import text_file
from cio_jax.cli._outputs import plot_dir
from cio_jax.cli._parser import Command


def register(sub) -> None:
    p = sub.add_parser(
        "sweep", help="Monte-Carlo sweep over any stage's parameters (resumable, parallel, Dask)",
        description="Run the sweep in SPEC.toml: simulate once per (scenario, chunk), re-run sensors, observers "
                    "and detector for every point, merge per-point metrics with Monte-Carlo standard errors. "
                    "Writes DIR/results.csv (one row per point), DIR/results.json, DIR/manifest.json, "
                    "DIR/units/. See docs/sweeps.md.")
    p.add_argument("spec", metavar="SPEC.toml", type=text_file, help="sweep spec (examples in sweeps/*.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (new, or a sweep to --resume)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out (finished units are kept)")
    p.add_argument("--workers", type=count(1, 256), default=1, metavar="N",
                   help="local worker processes (default 1: in this process)")
    p.add_argument("--scheduler", metavar="ADDR", help="run on a Dask cluster, e.g. tcp://HOST:8786")
    p.add_argument("--episodes-dir", metavar="DIR",
                   help="keep simulated episodes here and reuse them (same seed, scenario and chunks)")
    p.add_argument("--plot", nargs="?", type=plot_dir, const="", default=None, metavar="DIR",
                   help="write heatmaps, Pareto fronts and threshold curves into DIR (default: OUT/plots)")
    add_json(p)
    add_quiet(p)
    p.set_defaults(func=Command("sweep"))
