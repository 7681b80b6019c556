"""``cio navigate``: fly a maze on the IMU alone (closed loop: planner + online
estimators + controller in native MuJoCo) and report success, crashes and errors."""

from __future__ import annotations

from cio_jax.cli._adders import add_force, add_json, add_plot, add_precision, add_quiet, add_vehicle
from cio_jax.cli._counts import count, seed
from cio_jax.cli._numbers import nonneg_float, positive_float, positive_upto
from cio_jax.cli._parser import Command
from cio_jax.errors import CLIError


def register(sub) -> None:
    p = sub.add_parser(
        "navigate", help="navigate a maze on the IMU alone: reactive planner with CIO in the loop",
        description="Closed-loop navigation (paper §3.2, §4.4): the bouncing planner (16)/(17) with touchdowns "
                    "every 2 s, the observers + detector + EKF online at the sensor rate, the flight controller "
                    "on the estimate (docs/navigation.md).")
    p.add_argument("--maze", choices=("paper", "tunnel", "random"), default="paper",
                   help="paper: a paper-like maze with five turns; tunnel: straight; random: a random staircase "
                        "per episode from --seed")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--episodes", type=count(1, 4096), default=8)
    p.add_argument("--estimator", choices=("cio", "imu", "truth", "frozen"), default="cio",
                   help="cio: CIO EKF; imu: the same EKF without contact updates; truth: the true state (upper "
                        "bound); frozen: the initial state held (shows the loop uses the estimate)")
    p.add_argument("--filter", choices=("ins", "ekf"), default="ins",
                   help="the loop's filter: ins (default): the strapdown INS of cio evaluate (error-state EKF, "
                        "IMU as the input, aligned at rest before take-off); ekf: the robot_localization-family "
                        "EKF with bias states (the loop's filter before the INS; cio evaluate --estimator ekf)")
    p.add_argument("--start", choices=("align", "truth"), default="align",
                   help="INS start: align (default): the IMU-only alignment over a pre-mission rest before "
                        "take-off; truth: the true state at the first sample (a study option)")
    p.add_argument("--rest", type=nonneg_float, default=None, metavar="S",
                   help="pre-mission rest before take-off, seconds (rotors at hover, no control; default: for "
                        "the aligned INS 2, rolling 5; else 0)")
    p.add_argument("--mode", choices=("flying", "rolling"), default="flying",
                   help="flying: bounce off walls, floor and ceiling with touchdowns every 2 s; rolling: start on "
                        "the floor, back up, turn by (16), go (front collision: turn 90 deg); CIO also fuses the "
                        "wheel odometry and the rolling ground constraint")
    p.add_argument("--sensors", choices=("integrate", "point", "mahony"), default="integrate",
                   help="integrate (default): integrating IMU (interval means) + an AHRS with white attitude noise; "
                        "point: point-sampled IMU + the same AHRS; mahony: the simulator's defaults, integrating "
                        "IMU + the Mahony AHRS run online on the noisy IMU (docs/navigation.md: it fails in the loop)")
    p.add_argument("--no-bias-states", dest="bias_states", action="store_false",
                   help="--filter ekf: run the EKF without its accelerometer/gyro bias states (on by default, with the IMU's "
                        "specified turn-on bias as prior and its bias random walk: docs/navigation.md)")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="seconds per episode (default: paper/random 90, tunnel 40)")
    p.add_argument("--max-tilt", type=positive_upto(180.0, "degrees"), default=60.0, metavar="DEG", help="crash above this tilt")
    p.add_argument("--max-impact", type=positive_float, default=2.0, metavar="M_PER_S",
                   help="crash when a collision starts faster than this (normal speed)")
    p.add_argument("--speed", type=positive_upto(20.0, "m/s: a planner cruise speed"), default=0.8, metavar="M_PER_S",
                   help="planner cruise speed (the reference's horizontal speed)")
    p.add_argument("--gif", action="store_true", help="with --plot: also an animation of episode 0")
    add_plot(p, "write trajectory and error plots (PNG) into DIR")
    add_vehicle(p)
    add_json(p)
    add_quiet(p)
    add_precision(p, what="the online estimators (the MuJoCo physics is float64)")
    add_force(p)
    p.set_defaults(func=Command("navigate", check=check))


def check(args) -> None:
    """The option combinations the parser cannot check (``--start`` and ``--rest`` are the
    loop configuration's to check: ``cio_jax.navigation.loop_config``)."""
    if args.gif and not args.plot:
        raise CLIError("--gif: the animation is written into the --plot directory; give --plot DIR")
    if not args.bias_states and args.filter != "ekf":
        raise CLIError("--no-bias-states: applies to --filter ekf only (the INS always estimates the IMU biases)")
