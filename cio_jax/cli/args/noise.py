"""``cio noise``: IMU noise from a static segment (Allan deviation).

    cio noise LOG.h5 --static START:END [--episode I] [--out noise.json] [--json] [--plot DIR]

Computes the overlapping Allan deviation of the three gyro and three
accelerometer channels over ``START ≤ t < END`` (seconds on the log's time axis)
of one episode, reads off the angle/velocity random walk (slope −½), the bias
instability (the minimum) and the rate random walk (slope +½, when the segment
is long enough), and turns them into the EKF's R_gyro, R_accel and lower bounds
on the Q rates of the rate and acceleration states.  ``--out`` writes the JSON
that ``cio tune --init`` reads.  See docs/tuning.md.
"""

from __future__ import annotations

import argparse

from cio_jax.cli._counts import count
from cio_jax.cli._inputs import input_file
from cio_jax.cli._outputs import output_file, plot_dir
from cio_jax.cli._parser import Command


def _segment(text: str):
    try:
        a, b = text.split(":")
        return float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END in seconds (e.g. 0:60), got {text!r}") from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "noise", help="IMU noise from a static segment: Allan deviation -> R and Q rates (cio tune --init)",
        description=__doc__.split("\n")[0] + "  See docs/tuning.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (cio_jax.flightlog schema)")
    p.add_argument("--static", type=_segment, required=True, metavar="START:END",
                   help="the static (motionless) segment, seconds on the log's time axis")
    p.add_argument("--episode", type=count(0), default=0, metavar="I", help="which episode of a batch")
    p.add_argument("--out", metavar="noise.json", type=output_file(".json"), default=None, help="write the result as JSON")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="DIR", type=plot_dir, default=None, help="write the Allan deviation plot into DIR")
    p.set_defaults(func=Command("noise"))
