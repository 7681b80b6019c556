"""``cio evaluate``: score the CIO EKF against the IMU-only baseline on a log.

    cio evaluate LOG.h5 [--events auto|truth|detector] [--contact normal|parallel]
                 [--motion rigid|ros] [--attitude auto|on|off] [--bias] [--wheel]
                 [--ground on|off] [--when after|end|onset] [--delay S] [--episodes N]
                 [--json] [--plot DIR]

Needs truth (position, velocity, quat).  Collision updates come from
``--events``: ``truth`` (/truth/in_collision and /truth/normal), ``detector``
(the project's observers + detector (8) on the log: needs encoders, rotor data
and a vehicle), or ``auto`` (default: the detector when the log has encoders and
rotor data, else truth).  ``--when`` picks the update samples (default
``after``: each sample following an in-contact sample).  The filter (issue 10):
rigid-body kinematics (``--motion ros`` for robot_localization's model), the 1-D
normal update with the measured σ_n (``--contact parallel``: the paper's 3-D
update), the AHRS attitude when the log has one, the rolling ground-contact
constraint; ``--bias`` adds accelerometer/gyro bias states, ``--wheel`` wheel
odometry in rolling mode (CIO only: the IMU-only baseline never gets it).  Prints velocity RMSE
(overall, per mode, within 1 s after collision updates, over the last 10 %),
drift rate and NEES/NIS against 95 % chi-square bounds for CIO and IMU-only;
``--plot DIR`` writes figures like the paper's Fig. 10, 11 and 14 plus drift and
NEES.  Runs in float64.  See docs/ekf.md.
"""

from __future__ import annotations

import argparse
from cio_jax.errors import CLIError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="CIO EKF vs IMU-only: velocity RMSE, drift, NEES/NIS (paper Fig. 10, 11, 14)",
        description=__doc__.split("\n")[0] + "  See docs/ekf.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("log", metavar="LOG.h5", help="flight log (cio_jax.flightlog schema) with truth")
    p.add_argument("--events", choices=("auto", "truth", "detector"), default="auto",
                   help="collision source: auto = detector if the log has encoders and rotor data, else truth")
    p.add_argument("--when", choices=("after", "end", "onset"), default="after",
                   help="which samples of a contact get the pseudo-measurement")
    p.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="apply each collision update S seconds later (lets an unsaturated impact "
                        "spike pass through the acceleration state first; see docs/ekf.md)")
    p.add_argument("--contact", choices=("normal", "parallel"), default="normal",
                   help="normal: 1-D N^T v = 0 with the measured sigma_n; parallel: the paper's 3-D update "
                        "(14, 15), overconfident")
    p.add_argument("--motion", choices=("rigid", "ros"), default="rigid",
                   help="rigid: v' = a - w x v (body-frame kinematics); ros: robot_localization's model (no w x v)")
    p.add_argument("--bias", action="store_true", help="add accelerometer and gyro bias states (21-state filter)")
    p.add_argument("--wheel", action="store_true",
                   help="fuse wheel odometry r(gamma_y + omega) in rolling mode (gated by the detector)")
    p.add_argument("--ground", choices=("on", "off"), default="on",
                   help="rolling ground-contact constraint (no velocity along the axle or off the ground)")
    p.add_argument("--normal-std", type=float, default=None, metavar="MS",
                   help="sigma_n of the 1-D normal update [m/s] (default: the measured value, docs/ekf.md)")
    p.add_argument("--attitude", choices=("auto", "on", "off"), default="auto",
                   help="fuse /imu/attitude (auto: when the log has it)")
    p.add_argument("--accel-limit", type=float, default=None, metavar="MS2",
                   help="accelerometer saturation: samples with |a_i| >= limit are skipped")
    p.add_argument("--gyro-limit", type=float, default=None, metavar="RADS",
                   help="gyro saturation: samples with |w_i| >= limit are skipped")
    p.add_argument("--episodes", type=int, default=None, metavar="N", help="evaluate the first N episodes")
    p.add_argument("--params", metavar="tuned.json", default=None,
                   help="filter parameters from `cio tune` (its provenance JSON); see docs/tuning.md")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plot", metavar="DIR", default=None, help="write figures into DIR")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from cio_jax.cli._common import enable_x64, print_json

    enable_x64()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cio_jax.ekf import default_params
    from cio_jax.ekf import evaluate_log, plot_evaluation, run_batch
    from cio_jax.ekf._evaluate import evaluation_config
    from cio_jax.io import read_log

    if not (np.isfinite(args.delay) and args.delay >= 0):
        raise CLIError(f"--delay: expected a finite number >= 0, got {args.delay}")
    if args.episodes is not None and args.episodes < 1:
        raise CLIError(f"--episodes: expected an integer >= 1, got {args.episodes}")
    for flag, v in (("--accel-limit", args.accel_limit), ("--gyro-limit", args.gyro_limit),
                    ("--normal-std", args.normal_std)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise CLIError(f"{flag}: expected a finite number > 0, got {v}")
    log = read_log(args.log)
    if args.episodes is not None:
        log = log.episodes(slice(0, args.episodes))
    if args.attitude == "on" and log.attitude is None:
        raise CLIError("--attitude on: the log has no /imu/attitude")
    if args.wheel and log.encoder_counts is None:
        raise CLIError("--wheel: the log has no /encoder/counts")
    config = evaluation_config(log, contact=args.contact, motion=args.motion, attitude=args.attitude,
                               bias=args.bias, wheel=args.wheel, ground=args.ground == "on")
    extra = {} if args.normal_std is None else {"normal_std": args.normal_std}
    params = default_params(jnp.float64, bias=args.bias,
                            accel_limit=np.inf if args.accel_limit is None else args.accel_limit,
                            gyro_limit=np.inf if args.gyro_limit is None else args.gyro_limit, **extra)
    if args.params:
        from cio_jax.tuning import load_params
        params = load_params(args.params, base=params)[0]
    runner = jax.jit(run_batch, static_argnums=0)
    res = evaluate_log(log, events=args.events, config=config, params=params, runner=runner,
                       when=args.when, delay_s=args.delay)
    if args.plot:
        res["metrics"]["plots"] = plot_evaluation(res, args.plot)
    m = res["metrics"]
    if args.json:
        print_json(m)
        return 0
    print(f"{args.log}: {m['n_episodes']} episodes x {m['n_steps']} samples, events from {m['events']}, "
          f"contact model {m['contact_model']}, {m['n_collision_updates_cio']} collision updates")
    print(f"filter: motion {m['motion']}, attitude {'fused' if m['attitude_fused'] else 'not fused'}, "
          f"bias states {'on' if m['bias_states'] else 'off'}, ground constraint {'on' if m['ground_constraint'] else 'off'}, "
          f"wheel odometry {'on (CIO only)' if m['wheel_odometry'] else 'off'}")
    print(f"{'':32s}{'CIO':>10s}{'IMU only':>10s}")
    rows = [("velocity RMSE [m/s]", "vel_rmse"), ("  within 1 s after collisions", "vel_rmse_after_collision"),
            ("  last 10 % of the run", "vel_rmse_final"), ("drift rate [m/s per s]", "vel_drift_rate"),
            ("velocity NEES (mean, 3 dof)", "vel_nees_mean"), ("  fraction inside 95 % bounds", "vel_nees_inside")]
    for label, key in rows:
        a, b = m.get(f"{key}_cio"), m.get(f"{key}_imu")
        if a is None:
            continue
        print(f"{label:32s}{a:10.4f}{b:10.4f}")
    for mode in ("flying", "rolling"):
        if mode in m:
            mm = m[mode]
            print(f"{mode + ' velocity RMSE':32s}{mm['vel_rmse_cio']:10.4f}{mm['vel_rmse_imu']:10.4f}")
    if "vel_nees_bounds" in m:
        lo, hi = m["vel_nees_bounds"]
        print(f"NEES 95 % bounds for the average of {m['n_episodes']} episodes: [{lo:.3f}, {hi:.3f}]")
    for p in m.get("plots", []):
        print("wrote", p)
    return 0


__all__ = ["register"]
