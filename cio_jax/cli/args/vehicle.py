"""``cio vehicle``: derived quantities of a vehicle config."""

from __future__ import annotations

from cio_jax.cli._adders import add_json, add_vehicle
from cio_jax.cli._parser import Command


def register(sub) -> None:
    p = sub.add_parser("vehicle", help="print the vehicle's derived quantities (C_T, C_Q, hover speed, I_sys, mixer)")
    add_vehicle(p, "vehicle TOML file or a built-in name (rollocopter, crazyflie21, px4_450; default: the built-in "
                "Rollocopter, paper Table 1); --config is an alias")
    add_json(p)
    p.set_defaults(func=Command("vehicle"))
