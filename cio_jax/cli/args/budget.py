"""``cio budget``: how long the robot can fly before the velocity's 1-σ exceeds a
bound, from the filter's covariance propagation and the IMU noise, with and without
collisions every N seconds (docs/navigation.md, "Flight budget")."""

from __future__ import annotations

from cio_jax.cli._adders import add_force, add_json, add_quiet
from cio_jax.cli._counts import count
from cio_jax.cli._inputs import text_file
from cio_jax.cli._numbers import positive_float, positive_upto
from cio_jax.cli._parser import Command


def register(sub) -> None:
    p = sub.add_parser(
        "budget", help="flight time until the velocity 1-sigma exceeds a bound (with/without collisions)",
        description="Covariance propagation of a velocity + accelerometer-bias filter fed by the IMU noise model "
                    "(white noise, initial bias, bias random walk, AHRS tilt noise leaking gravity); a collision "
                    "is a zero-normal-velocity update every N s.  --monte-carlo checks it on the simulator's IMU.")
    p.add_argument("--imu", type=text_file, metavar="FILE", default=None,
                   help="TOML with the IMU noise (a [sensors] table or top-level keys: accel_density, accel_bias0, "
                        "accel_bias_rw, ahrs_sigma, ...; default: the built-in consumer MEMS IMU)")
    p.add_argument("--bound", type=positive_upto(1e3, "m/s"), default=0.5, metavar="M_PER_S", help="velocity 1-sigma bound")
    p.add_argument("--collision-every", type=positive_float, default=2.0, metavar="S",
                   help="seconds between collisions (each a 1-D normal-velocity update) for the second budget")
    p.add_argument("--normal-std", type=positive_upto(1e3, "m/s"), default=0.05, metavar="M_PER_S",
                   help="sigma of the collision's zero-normal-velocity measurement")
    p.add_argument("--axis", choices=("horizontal", "vertical"), default="horizontal",
                   help="horizontal axes also get gravity leaking through the AHRS attitude error")
    p.add_argument("--horizon", type=positive_float, default=600.0, metavar="S", help="longest time considered")
    p.add_argument("--rate", type=positive_float, default=100.0, metavar="HZ", help="IMU sample rate")
    p.add_argument("--monte-carlo", type=count(0, 100000), default=0, metavar="N",
                   help="also run N Monte-Carlo runs of the simulator's IMU through the filter and compare")
    add_json(p)
    add_quiet(p)
    add_force(p)
    p.set_defaults(func=Command("budget"))
