"""``cio budget``: how long the robot can fly before the velocity's 1-σ exceeds a
bound, from the filter's covariance propagation and the IMU noise, with and without
collisions every N seconds (docs/navigation.md, "Flight budget")."""

from __future__ import annotations

import numpy as np

from cio_jax.cli._common import enable_x64
from cio_jax.cli._options import (add_force, add_json, add_quiet, check_budget, count, positive_float, positive_upto,
                                  print_json, progress, text_file)
from cio_jax.navigation import BudgetModel, budget, load_imu, monte_carlo, propagate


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
    p.set_defaults(func=run)


def run(args) -> int:
    enable_x64()
    n = float(args.horizon) * float(args.rate)  # samples of the propagated curves (and of each MC run)
    check_budget(n * 8 * 16 + (min(500, args.monte_carlo) * n * 8 * 8 if args.monte_carlo else 0),
                 f"a {args.horizon:g} s horizon at {args.rate:g} Hz ({n:.3g} samples)", args, "--horizon")
    sp, label = load_imu(args.imu)
    dt = 1.0 / args.rate
    m = BudgetModel.from_sensors(sp, dt, args.normal_std, args.axis)
    out = budget(m, args.bound, collision_every=args.collision_every, horizon=args.horizon)
    out.update(imu=label, axis=args.axis, rate_hz=args.rate, model=m._asdict())
    if args.monte_carlo:
        with progress(2, "budget Monte Carlo", args, unit="case") as bar:
            for key, every in (("no_collisions", None), ("with_collisions", args.collision_every)):
                t, s, _ = propagate(m, args.horizon, every)
                mc = monte_carlo(m, sp, args.horizon, collision_every=every, runs=args.monte_carlo,
                                 axis=0 if args.axis == "horizontal" else 2, chunk=min(500, args.monte_carlo))
                above = np.nonzero(mc > args.bound)[0]
                out[key]["monte_carlo"] = {"runs": args.monte_carlo,
                                           "time_s": float(t[above[0]]) if above.size else None,
                                           "max_sigma_ratio_mc_over_theory": float(np.max(mc[10:] / s[10:]))}
                bar.update(1)
    if args.json:
        print_json(out)
    else:
        render(args, out, label)
    return 0


def render(args, out: dict, label: str) -> None:
    """The budgets as text (and the Monte-Carlo checks when run)."""
    nc = out["no_collisions"]["time_s"]
    print(f"IMU: {label}; {args.axis} velocity 1-sigma bound {args.bound} m/s")
    print(f"  no collisions: exceeded after {'never (within %g s)' % args.horizon if nc is None else f'{nc:.1f} s'}")
    w = out["with_collisions"]
    wt = w["time_s"]
    print(f"  a collision every {args.collision_every:g} s: "
          f"{'bounded' if wt is None else f'exceeded after {wt:.1f} s'} (peak 1-sigma {w['peak_sigma_mps']:.3f} m/s)")
    for key in ("no_collisions", "with_collisions"):
        mcd = out[key].get("monte_carlo")
        if mcd:
            tm = "never" if mcd["time_s"] is None else f"{mcd['time_s']:.1f} s"
            print(f"  Monte Carlo ({mcd['runs']} runs), {key.replace('_', ' ')}: time {tm}")
