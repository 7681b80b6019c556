"""``cio noise``: run ``cio_jax.tuning.noise_log`` on a static segment and render the Allan deviation.
The parser is ``cio_jax.cli.args.noise``."""

from __future__ import annotations

import math
import sys

from cio_jax.cli._fields import value_error
from cio_jax.cli._options import print_json, progress, write_text_atomic
from cio_jax.io import read_log
from cio_jax.jsonio import to_json
from cio_jax.tuning import TuningError, noise_log, plot_allan


def run(args) -> int:
    log = read_log(args.log)
    start, end = args.static
    try:
        with progress(1, "noise (Allan deviation)", args, unit="stage") as bar:   # long static segments take a while
            res = noise_log(log, episode=args.episode, start=start, end=end, source=str(args.log))
            bar.update(1)
    except TuningError as e:
        raise value_error(e, "noise") from None
    st = res["stillness"]
    if not st["static"]:
        print(f"cio noise: warning: {args.log} {start:g}-{end:g} s is not static (within {st['window_s']:.3g} s the "
              f"IMU turned by up to {st['max_rotation_deg']:.3g} deg, limit {st['thresholds']['rotation_deg']:g}; "
              f"accelerometer window means spread {st['accel_window_mean_spread_m_s2']:.3g} m/s^2, limit "
              f"{st['thresholds']['accel_m_s2']:g}): the Allan figures below measure that motion, not the sensor "
              "noise; choose a motionless segment (docs/tuning.md)", file=sys.stderr)
    if args.plot:
        res["plots"] = plot_allan(res, args.plot)
    if args.out:
        write_text_atomic(args.out, to_json(res, indent=2), "--out")
    if args.json:
        print_json({k: v for k, v in res.items() if k != "channels"} | {"out": args.out})
        return 0
    render(res, args)
    return 0


def render(res: dict, args) -> None:
    """The text report of ``cio noise``."""
    s = res["summary"]
    start, end = args.static
    u0, u1 = res["segment_used"]
    clipped = f" (requested {start:g}-{end:g} s, clipped to the log)" if res["segment_clipped"] else ""
    print(f"{args.log} episode {res['episode']}: static {u0:g}-{u1:g} s{clipped}, "
          f"{res['channels']['gyro_x']['n_samples']} samples at {res['rate_hz']:.1f} Hz")
    fmt = lambda v: "   n/a   " if v is None or not math.isfinite(v) else f"{v:9.3g}"  # noqa: E731
    print(f"{'':38s}{'x':>9s}{'y':>9s}{'z':>9s}")
    for label, key in (("angle random walk [rad/sqrt(s)]", "angle_random_walk_rad_per_sqrt_s"),
                       ("gyro bias instability [rad/s]", "gyro_bias_instability_rad_per_s"),
                       ("gyro rate random walk [rad/s/sqrt(s)]", "gyro_rate_random_walk"),
                       ("velocity random walk [m/s/sqrt(s)]", "velocity_random_walk_m_per_s_per_sqrt_s"),
                       ("accel bias instability [m/s2]", "accel_bias_instability_m_per_s2"),
                       ("accel rate random walk [m/s2/sqrt(s)]", "accel_rate_random_walk")):
        print(f"{label:38s}" + "".join(fmt(v) for v in s[key]))
    k = res["ekf"]
    print("EKF: R_gyro diag " + ", ".join(f"{v:.3g}" for v in k["R_gyro"]) + " (rad/s)^2; R_accel diag "
          + ", ".join(f"{v:.3g}" for v in k["R_accel"]) + " (m/s^2)^2")
    print("     Q rate lower bounds: rates " + ", ".join(f"{v:.3g}" for v in k["Q_rate"]) + "; accelerations "
          + ", ".join(f"{v:.3g}" for v in k["Q_accel"]))
    for p in res.get("plots", []):
        print("wrote", p)
    if args.out:
        print("wrote", args.out, "(cio tune --init)")


__all__ = ["register"]
