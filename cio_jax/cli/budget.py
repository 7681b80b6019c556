"""``cio budget``: run ``cio_jax.navigation.budget`` (and its Monte Carlo) and render the flight budget.
The parser is ``cio_jax.cli.args.budget``."""

from __future__ import annotations

import numpy as np

from cio_jax.cli._common import enable_x64
from cio_jax.cli._options import check_budget, print_json, progress
from cio_jax.navigation import BudgetModel, budget, load_imu, monte_carlo, propagate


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
