"""``cio navigate``: fly a maze on the IMU alone (closed loop: planner + online
estimators + controller in native MuJoCo) and report success, crashes and errors."""

from __future__ import annotations

import sys
import time

from cio_jax import model
from cio_jax.cli._options import (add_force, add_json, add_plot, add_precision, add_quiet, add_vehicle, apply_precision,
                                  check_budget, count, fmt_metric, nonneg_float, positive_float, positive_upto,
                                  print_json, progress, seed)
from cio_jax.errors import CLIError
from cio_jax.navigation import (DEFAULT_TIME_LIMIT, Limits, animate_episode, default_rest, loop_config, navigate,
                                planner_params, plot_errors, plot_trajectories)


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
    p.set_defaults(func=run)


def run(args) -> int:
    if args.gif and not args.plot:
        raise CLIError("--gif: the animation is written into the --plot directory; give --plot DIR")
    if not args.bias_states and args.filter != "ekf":
        raise CLIError("--no-bias-states: applies to --filter ekf only (the INS always estimates the IMU biases)")
    if args.start != "align" and args.filter != "ins":
        raise CLIError(f"--start: {args.start!r} applies to --filter ins only")
    if args.rest is not None and args.rest >= 60:
        raise CLIError(f"--rest: expected seconds in [0, 60), got {args.rest:g}")
    if args.rest is not None and args.rest < 0.01 and args.filter == "ins" and args.start == "align":
        raise CLIError(f"--rest: the aligned INS start needs a pre-mission rest (>= 0.01 s; 2 s by default), "
                       f"got {args.rest:g}")
    apply_precision(args)
    cfg = model.load(getattr(args, "vehicle", None))
    tl = args.time_limit or DEFAULT_TIME_LIMIT[args.maze]
    rest = args.rest if args.rest is not None else default_rest(args.mode, args.filter, args.start)
    steps = (tl + rest) / res_dt
    # noise drawn up front (accel, gyro, AHRS, rotors) and the per-step records, float64:
    # refuse before XLA is asked for an array it cannot even describe (it aborts the process)
    check_budget(float(args.episodes) * steps * 8 * (9 + cfg.n_rotors + 90),
                 f"{args.episodes} episode(s) of {tl:g} s at {1 / res_dt:g} Hz", args, "--time-limit")
    t0 = time.perf_counter()
    config = loop_config(args.estimator, mode=args.mode, filter=args.filter, start=args.start, rest_s=args.rest,
                         bias_states=args.bias_states, sensors=args.sensors)
    with progress(int(round(tl + rest)), f"navigate {args.maze} ({args.estimator}, {args.filter})", args,
                  unit="s") as bar:
        res, out, s = navigate(cfg, args.maze, episodes=args.episodes, estimator=args.estimator, seed=args.seed,
                               time_limit=tl, limits=Limits(max_tilt_deg=args.max_tilt, max_impact_speed=args.max_impact),
                               planner=planner_params(speed=args.speed),
                               progress=lambda k, T: bar.set(int(k * res_dt)), mode=args.mode, config=config)
    s["wall_time_s"] = time.perf_counter() - t0
    s["speed_mps"] = args.speed
    s["float"] = str(getattr(res.records.vel_est, "dtype", "float64"))
    if args.plot:
        tag = (f"{args.maze}_{args.estimator}_" + ("" if args.filter == "ins" else f"{args.filter}_")
               + ("" if args.start == "align" else f"{args.start}_") + ("" if args.mode == "flying" else "rolling_")
               + ("" if args.sensors == "integrate" else f"{args.sensors}_")
               + ("" if args.speed == 0.8 else f"v{args.speed:g}_") + ("" if args.bias_states else "nobias_"))
        paths = plot_trajectories({args.estimator: (res, out)}, args.plot, prefix=tag)
        paths += plot_errors({args.estimator: (res, out)}, args.plot, prefix=tag)
        if args.gif:
            paths.append(animate_episode(res, out, args.plot, 0, prefix=tag))
        s["plots"] = paths
    if args.json:
        print_json(s)
    else:
        render(args, s)
    return 0


def render(args, s: dict) -> None:
    """The one-line summary (and the INS alignment's message on stderr)."""
    f = lambda v, spec: fmt_metric(v, spec, "no samples")  # noqa: E731
    tg = s["time_to_goal_median_s"]
    al = s.get("alignment") or {}
    if al.get("message"):
        print(al["message"], file=sys.stderr)
    print(f"{args.maze} maze, {s['episodes']} episodes, estimator {args.estimator} ({args.filter}): success "
          f"{100 * s['success_rate']:.0f} %, crash {100 * s['crash_rate']:.0f} % {s['crash_reasons']}, "
          f"time to goal (median) {'n/a (no episode reached the goal)' if tg is None else f'{tg:.1f} s'}, "
          f"velocity RMSE {f(s['vel_rmse'], '.3f')} m/s (first/last quarter "
          f"{f(s['vel_err_first_quarter'], '.3f')}/{f(s['vel_err_last_quarter'], '.3f')}), "
          f"{f(s['collisions_per_min'], '.1f')} collisions/min; {s['wall_time_s']:.0f} s wall")


res_dt = 0.01  # the loop's sample time (progress in simulated seconds)
