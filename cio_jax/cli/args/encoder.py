"""``cio encoder``: the encoder-resolution rule (paper (10), made exact).

    cio encoder --ts 0.01 --tau 0.1 --signal 0.05 [--inertia 0.00975]
                [--estimator direct|momentum] [--gain 10] [--json] [--plot FILE.png]

Prints, for each formula (exact Lyapunov theory, the paper's (27), the paper's (10)
as printed), the least encoder resolution R such that 3 sigma of the wheel-torque
estimate stays below the signal S: real-valued and the integer to buy.  ``--plot``
draws the torque noise (3 sigma) against R: theory lines and Monte-Carlo points
(a wheel whose error is white, and a real wheel at ``--mc-speed``).
"""

from __future__ import annotations

import argparse

from cio_jax.cli._adders import add_force, add_quiet
from cio_jax.cli._counts import count, seed
from cio_jax.cli._limits import LIMITS, check_budget, check_time_constant
from cio_jax.cli._numbers import nonneg_float, positive_float
from cio_jax.cli._outputs import plot_target
from cio_jax.cli._parser import Command
from cio_jax.errors import CLIError

LIMITS.setdefault("mc_samples", 10**9)  # encoder Monte Carlo: points x episodes x steps


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "encoder",
        help="required encoder resolution for wheel-torque detection (paper (10), exact)",
        description=__doc__.split("\n")[0] + "  See docs/quantization.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--ts", type=positive_float, required=True, metavar="S", help="sampling period T_s [s]")
    p.add_argument("--tau", type=positive_float, required=True, metavar="S",
                   help="pseudo-differentiator time constant tau [s]")
    p.add_argument("--signal", type=positive_float, required=True, metavar="NM",
                   help="detection signal S [N m]; the rule is n_sigma * sigma <= S")
    p.add_argument("--inertia", type=positive_float, default=None, metavar="KGM2",
                   help="wheel spin inertia J [kg m^2] (default: the vehicle config's, Table 1)")
    p.add_argument("--estimator", choices=("direct", "momentum"), default="direct",
                   help="direct: J x two pseudo-differentiators; momentum: observer (5c) on J w")
    p.add_argument("--gain", type=positive_float, default=None, metavar="PER_S",
                   help="K_we of the momentum observer [1/s] (default: the vehicle config's)")
    p.add_argument("--form", choices=("paper", "unit"), default="paper",
                   help="discretisation: paper = (25b) as printed; unit = unit ramp gain "
                        "(cio_jax.observers' default pd_form)")
    p.add_argument("--n-sigma", type=positive_float, default=3.0, help="multiple of sigma kept below S")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--plot", metavar="DIR|FILE.png", default=None, type=plot_target,
                   help="draw 3 sigma of the torque noise against R (theory lines, Monte-Carlo points) into "
                        "DIR/encoder_noise.png, or into FILE (.png, .pdf, .svg)")
    p.add_argument("--bits-range", type=count(1, 32), nargs=2, default=(4, 14), metavar=("MIN", "MAX"),
                   help="R range of the plot")
    p.add_argument("--mc-speed", type=nonneg_float, default=None, metavar="RAD_S",
                   help="wheel rate of the 'real wheel' Monte-Carlo points (default: 1 m/s ground speed)")
    p.add_argument("--mc-episodes", type=count(2), default=8, help="Monte-Carlo episodes per point")
    p.add_argument("--mc-steps", type=count(100), default=3000, help="Monte-Carlo samples per episode")
    p.add_argument("--no-mc", action="store_true", help="plot theory lines only")
    p.add_argument("--seed", type=seed, default=0, help="Monte-Carlo PRNG seed (0 .. 2^32-1)")
    add_quiet(p)
    add_force(p, f"Monte Carlo beyond {LIMITS['mc_samples']:.0e} samples or half the available RAM")
    p.set_defaults(func=Command("encoder", check=check))


def check(args) -> None:
    """What the argument types cannot check alone: the plot's range and its budget."""
    lo, hi = args.bits_range
    if not (1 <= lo < hi <= 32):
        raise CLIError(f"--bits-range: expected 1 <= MIN < MAX <= 32, got {lo} {hi}")
    check_time_constant("--tau / --ts", args.tau, args.ts, "--ts")
    if args.plot and not args.no_mc:
        points = hi - lo + 1
        n = points * args.mc_episodes * args.mc_steps
        if n > LIMITS["mc_samples"] and not args.force:
            raise CLIError(f"--mc-steps / --mc-episodes: the Monte Carlo would run {n:.3g} samples "
                           f"({points} points x {args.mc_episodes} episodes x {args.mc_steps} steps), beyond the "
                           f"bound of {LIMITS['mc_samples']:.0e} (ask for less, or --force)")
        # two runs, a few float64 arrays per (point, episode, step) while vmapped
        check_budget(2 * 4 * 8 * n, "the Monte Carlo", args, "--mc-steps")
