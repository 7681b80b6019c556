"""``cio demo``: the whole data flow on built-in defaults, in about a minute.

scenario (flying wall collisions) -> native MuJoCo -> IMU/encoder models -> force
observer (5a) -> detector (8, force term) -> metrics against MuJoCo's contact
forces -> HDF5 log.  The work is ``cio_jax.pipeline.demo``; this module parses and
renders.
"""

from __future__ import annotations

from cio_jax.cli._adders import add_force, add_json, add_precision, add_quiet, add_vehicle
from cio_jax.cli._counts import count, seed
from cio_jax.cli._limits import LIMITS
from cio_jax.cli._numbers import positive_float
from cio_jax.cli._outputs import H5_SUFFIXES, output_file
from cio_jax.cli._parser import Command


def register(sub) -> None:
    p = sub.add_parser("demo", help="simulate flying wall collisions, detect them from the IMU, score, write a log")
    p.add_argument("--episodes", type=count(1), default=64, help="episodes to simulate")
    p.add_argument("--seed", type=seed, default=0, help="PRNG seed (0 .. 2^32-1)")
    add_vehicle(p)
    p.add_argument("--threshold", type=positive_float, default=None, metavar="N",
                   help="detection threshold on sqrt(W) [N] (default: the detector's default)")
    p.add_argument("--out", default="cio_demo.h5", metavar="FILE.h5", type=output_file(*H5_SUFFIXES),
                   help="where to write the simulated log")
    add_json(p)
    add_quiet(p)
    add_precision(p, what="the observers and the detector (the simulation always runs in float64)")
    add_force(p, f"more than {LIMITS['episodes']:.0e} episodes")
    p.set_defaults(func=Command("demo"))
