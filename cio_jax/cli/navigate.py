"""``cio navigate``: run ``cio_jax.navigation.navigate`` and render the one-line summary.
The parser is ``cio_jax.cli.args.navigate``."""

from __future__ import annotations

import sys
import time

from cio_jax import model
from cio_jax.cli._options import apply_precision, check_budget, fmt_metric, print_json, progress
from cio_jax.navigation import (DEFAULT_TIME_LIMIT, Limits, animate_episode, default_rest, loop_config, navigate,
                                planner_params, plot_errors, plot_trajectories)


def run(args) -> int:
    apply_precision(args)
    config = loop_config(args.estimator, mode=args.mode, filter=args.filter, start=args.start, rest_s=args.rest,
                         bias_states=args.bias_states, sensors=args.sensors)   # checks --start, --rest
    cfg = model.load(getattr(args, "vehicle", None))
    tl = args.time_limit or DEFAULT_TIME_LIMIT[args.maze]
    rest = args.rest if args.rest is not None else default_rest(args.mode, args.filter, args.start)
    steps = (tl + rest) / res_dt
    # noise drawn up front (accel, gyro, AHRS, rotors) and the per-step records, float64:
    # refuse before XLA is asked for an array it cannot even describe (it aborts the process)
    check_budget(float(args.episodes) * steps * 8 * (9 + cfg.n_rotors + 90),
                 f"{args.episodes} episode(s) of {tl:g} s at {1 / res_dt:g} Hz", args, "--time-limit")
    t0 = time.perf_counter()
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
