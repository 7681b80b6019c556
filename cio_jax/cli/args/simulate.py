"""``cio simulate``: simulate a batch of episodes into a flight log."""

from __future__ import annotations

from cio_jax.cli._adders import add_force, add_json, add_quiet, add_vehicle
from cio_jax.cli._counts import count, seed
from cio_jax.cli._inputs import name_or_file
from cio_jax.cli._limits import LIMITS
from cio_jax.cli._names import FAMILIES
from cio_jax.cli._numbers import vector3
from cio_jax.cli._outputs import H5_SUFFIXES, output_file
from cio_jax.cli._parser import Command


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate episodes (MuJoCo) into an HDF5 flight log",
        description="Scenario families: " + ", ".join(FAMILIES) + " (default: wall = flying wall collisions), "
                    "or a TOML file with a [scenario] table (see docs/simulation.md).")
    p.add_argument("--scenario", default="wall", metavar="NAME|FILE", type=name_or_file,
                   help="one of: " + ", ".join(FAMILIES) + "; or a scenario .toml file")
    p.add_argument("--episodes", type=count(1), default=64, help="episodes to simulate")
    p.add_argument("--backend", choices=("native", "mjx"), default="native")
    p.add_argument("--seed", type=seed, default=0, help="PRNG seed (0 .. 2^32-1)")
    add_vehicle(p)
    p.add_argument("--chunk", type=count(1), default=256, help="episodes simulated (and written) per chunk")
    p.add_argument("--encoder-bits", type=count(1, 32), default=None,
                   help="encoder resolution R (2^R counts/rev; default 12, or the scenario file's [sensors])")
    p.add_argument("--no-drag", dest="drag", action="store_false",
                   help="simulate without aerodynamic drag (default: drag on where the vehicle has a [drag] table)")
    p.add_argument("--wind", type=vector3, default=None, metavar="WX,WY,WZ",
                   help="constant wind, world frame [m/s] (needs drag; default: 0,0,0, still air)")
    p.add_argument("--out", required=True, metavar="FILE.h5", type=output_file(*H5_SUFFIXES))
    add_json(p)
    add_quiet(p)
    add_force(p, f"more than {LIMITS['episodes']:.0e} episodes or chunks beyond half the available RAM")
    p.set_defaults(func=Command("simulate"))
