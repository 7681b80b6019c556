"""``cio evaluate``: score the CIO EKF against the IMU-only baseline on a log.

    cio evaluate LOG.h5 [--events auto|truth|detector|none] [--contact normal|parallel]
                 [--motion rigid|ros] [--attitude auto|on|off] [--bias] [--wheel]
                 [--ground on|off] [--when after|end|onset] [--delay S] [--episodes N]
                 [--json] [--plot DIR]

Scores against truth (position, velocity, quat) or, on a logged flight without
truth, against the log's reference trajectory (``/reference``: motion capture or
the flight stack's own estimate, imported through the mapping), labelled "vs
reference (source)"; the initial state is the truth (or the reference) at the
first sample.  Collision updates come from ``--events``: ``truth``
(/truth/in_collision and /truth/normal), ``detector`` (the project's observers +
detector (8) on the log), ``none`` (no collision updates: CIO equals IMU-only), or
``auto`` (default: the detector when the log has what it needs, else truth when
the log has collision truth, else none).  ``--when`` picks the update samples (default
``after``: each sample following an in-contact sample).  The filter (issue 10):
rigid-body kinematics (``--motion ros`` for robot_localization's model), the 1-D
normal update with the measured σ_n (``--contact parallel``: the paper's 3-D
update), the AHRS attitude when the log has one, the rolling ground-contact
constraint; ``--bias`` adds accelerometer/gyro bias states, ``--wheel`` wheel
odometry in rolling mode (CIO only: the IMU-only baseline never gets it).  Prints velocity RMSE
(overall, per mode, within 1 s after collision updates, over the last 10 %),
drift rate and NEES/NIS against 95 % chi-square bounds for CIO and IMU-only;
``--plot DIR`` writes figures like the paper's Fig. 10, 11 and 14 plus drift and
NEES.  Runs in float64 unless ``--float32``.  See docs/ekf.md.
"""

from __future__ import annotations

import argparse

from cio_jax.cli._options import (add_episodes, add_plot, add_precision, apply_precision, add_quiet, add_vehicle, fmt_metric, input_file,
                                  nonneg_float, positive_float, positive_upto, progress)
from cio_jax.errors import CLIError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="CIO EKF vs IMU-only: velocity RMSE, drift, NEES/NIS (paper Fig. 10, 11, 14)",
        description=__doc__.split("\n")[0] + "  See docs/ekf.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("log", metavar="LOG.h5", type=input_file,
                   help="flight log (cio_jax.flightlog schema) with truth or a /reference trajectory")
    p.add_argument("--events", choices=("auto", "truth", "detector", "none"), default="auto",
                   help="collision source: auto = the detector when the log has what it needs, else truth when "
                        "present, else none (no collision updates)")
    p.add_argument("--when", choices=("after", "end", "onset"), default="after",
                   help="which samples of a contact get the pseudo-measurement")
    p.add_argument("--delay", type=nonneg_float, default=0.0, metavar="S",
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
    p.add_argument("--normal-std", type=positive_upto(1e3, "m/s"), default=None, metavar="MS",
                   help="sigma_n of the 1-D normal update [m/s] (default: the measured value, docs/ekf.md)")
    p.add_argument("--attitude", choices=("auto", "on", "off"), default="auto",
                   help="fuse /imu/attitude (auto: when the log has it)")
    p.add_argument("--accel-limit", type=positive_float, default=None, metavar="MS2",
                   help="accelerometer saturation: samples with |a_i| >= limit are skipped")
    p.add_argument("--gyro-limit", type=positive_float, default=None, metavar="RADS",
                   help="gyro saturation: samples with |w_i| >= limit are skipped")
    add_episodes(p, "episodes to evaluate: N, A:B, A:, :B or i,j,k (default: all; ':4' = the first four)")
    add_vehicle(p, "vehicle TOML for --events detector (default: the log's vehicle_toml); --config is an alias")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON (undefined metrics: null)")
    add_plot(p, "write figures into DIR")
    add_quiet(p)
    add_precision(p, what="both filters")
    p.add_argument("--params", metavar="tuned.json", type=input_file, default=None,
                   help="filter parameters from `cio tune` (its provenance JSON); see docs/tuning.md")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from cio_jax.cli._common import print_json

    dtype = apply_precision(args)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cio_jax.ekf import default_params
    from cio_jax.ekf import run_batch
    from cio_jax.pipeline import evaluate_log, evaluation_config, plot_evaluation

    from cio_jax.cli._common import check_rotors, check_time, read_log_selected

    log = read_log_selected(args.log, args.episodes)
    check_time(log, "cio evaluate")
    from cio_jax.errors import CioError
    from cio_jax.pipeline.evaluate import check_delay, score_target

    try:
        check_delay(log, args.delay)
    except CioError as e:
        raise CLIError(str(e)) from None
    score_target(log)   # what it scores against: a one-line error before anything compiles
    if args.vehicle:
        from cio_jax.cli._common import load_vehicle

        cfg, _ = load_vehicle(args.vehicle, log, args, "cio evaluate")
        check_rotors(cfg, log)
        log = log.replace(vehicle_toml=cfg.to_toml())
    elif log.vehicle_toml:
        check_rotors(log.vehicle(), log, "/@vehicle_toml")
    if args.attitude == "on" and log.attitude is None:
        raise CLIError("--attitude on: the log has no /imu/attitude")
    if args.wheel and log.encoder_counts is None:
        raise CLIError("--wheel: the log has no /encoder/counts")
    config = evaluation_config(log, contact=args.contact, motion=args.motion, attitude=args.attitude,
                               bias=args.bias, wheel=args.wheel, ground=args.ground == "on")
    extra = {} if args.normal_std is None else {"normal_std": args.normal_std}
    params = default_params(dtype, bias=args.bias,
                            accel_limit=np.inf if args.accel_limit is None else args.accel_limit,
                            gyro_limit=np.inf if args.gyro_limit is None else args.gyro_limit, **extra)
    node_cfg = None
    if args.params:
        from cio_jax.tuning import load_params
        params, _, tuned_cfg, export = _load_tuned(load_params, args.params, params)
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, params)
        if tuned_cfg.get("node"):
            node_cfg = (tuned_cfg, export)
    runner = jax.jit(run_batch, static_argnums=0)
    if node_cfg is not None:
        # robot_localization's node, as `cio tune --out` exported it: the IMU-only column is the node
        config, runner = _node_evaluation(node_cfg, log, args, runner, dtype)
    with progress(1, "evaluate (compiles first)", args, unit="run") as bar:
        res = evaluate_log(log, events=args.events, config=config, params=params, runner=runner,
                           when=args.when, delay_s=args.delay)
        bar.update(1)
    if args.plot:
        res["metrics"]["plots"] = plot_evaluation(res, args.plot)
    m = res["metrics"]
    m["node_parity"] = node_cfg is not None
    if args.json:
        print_json(m, reasons={"vel_rmse_after_collision_cio": "no collision updates",
                               "vel_rmse_after_collision_imu": "no collision updates",
                               "vel_rmse_after_collision_ratio_cio_over_imu": "no collision updates"})
        return 0
    print(f"{args.log}: {m['n_episodes']} episodes x {m['n_steps']} samples, events from {m['events']}, "
          f"contact model {m['contact_model']}, {m['n_collision_updates_cio']} collision updates")
    if args.events == "auto" and m.get("events_reason", "").startswith("auto: the detector cannot"):
        print(f"events: {m['events_reason']}")
    ref = "reference_source" in m
    if ref:
        comps = ", ".join(m["reference_components"])
        print(f"scored against the reference: {m['reference_source']} (not ground truth), velocity in the "
              f"{m['reference_frame']} frame, components {comps}; {m['n_scored_samples']} samples with a reference")
        print(f"initial state: {m['initial_state']}")
    vs = " vs reference" if ref else ""
    print(f"filter: motion {m['motion']}, attitude {'fused' if m['attitude_fused'] else 'not fused'}, "
          f"bias states {'on' if m['bias_states'] else 'off'}, ground constraint {'on' if m['ground_constraint'] else 'off'}, "
          f"wheel odometry {'on (CIO only)' if m['wheel_odometry'] else 'off'}")
    w = 40
    print(f"{'':{w}s}{'CIO':>10s}{'IMU only':>10s}")
    rows = [(f"velocity RMSE{vs} [m/s]", "vel_rmse"), ("  within 1 s after collisions", "vel_rmse_after_collision"),
            ("  last 10 % of the run", "vel_rmse_final"), (f"drift rate{vs} [m/s per s]", "vel_drift_rate"),
            ("velocity NEES (mean, 3 dof)", "vel_nees_mean"), ("  fraction inside 95 % bounds", "vel_nees_inside")]
    reasons = {"vel_rmse_after_collision": "no collision updates"}
    footnotes: list[str] = []

    def cell(v, why):
        # a number, or "n/a" with its reason once below the table (a reason never
        # runs into the next column)
        text = fmt_metric(v, "10.4f", why)
        if text.startswith("n/a"):
            note = f"{why}" if text == f"n/a ({why})" else text[5:-1]
            if note not in footnotes:
                footnotes.append(note)
            return f"n/a [{footnotes.index(note) + 1}]"
        return text

    for label, key in rows:
        if f"{key}_cio" not in m:
            continue
        a, b = m.get(f"{key}_cio"), m.get(f"{key}_imu")
        why = reasons.get(key, "undefined")
        print(f"{label:{w}s}{cell(a, why):>10s}{cell(b, why):>10s}")
    wheelless = bool(log.vehicle_toml) and not log.vehicle().has_wheels   # /mode 1 = on the ground
    for mode in ("flying", "rolling"):
        if mode in m:
            mm = m[mode]
            name = "on the ground" if mode == "rolling" and wheelless else mode
            print(f"{name + ' velocity RMSE' + vs:{w}s}{cell(mm['vel_rmse_cio'], 'no samples'):>10s}"
                  f"{cell(mm['vel_rmse_imu'], 'no samples'):>10s}")
    for i, note in enumerate(footnotes, 1):
        print(f"  [{i}] n/a ({note})")
    if ref:
        print("  (no NEES against a reference: it is not ground truth)")
    if "vel_nees_bounds" in m:
        lo, hi = m["vel_nees_bounds"]
        print(f"NEES 95 % bounds for the average of {m['n_episodes']} episodes: [{lo:.3f}, {hi:.3f}]")
    for p in m.get("plots", []):
        print("wrote", p)
    return 0


def _load_tuned(load_params, path, base):
    """``load_params`` plus the provenance's ``export`` record (empty if none)."""
    import json

    params, P0, cfg = load_params(path, base=base)
    try:
        with open(path) as f:
            export = json.load(f).get("export") or {}
    except (OSError, ValueError):
        export = {}
    return params, P0, cfg or {}, export


def _node_evaluation(node_cfg, log, args, runner, dtype):
    """(config, runner) scoring robot_localization's node as ``cio tune --out``
    exported it (docs/tuning.md): the tuned node settings, orientation in the
    messages when the tuning log had it (the node removes gravity with it, fused
    or not), the exported initial_estimate_covariance, the timer's schedule."""
    import jax.numpy as jnp
    import numpy as np

    from cio_jax.ekf import EkfConfig, with_node_schedule

    cfg, export = node_cfg
    fields = {k: cfg[k] for k in ("use_attitude", "node_frequency", "node_sensor_timeout",
                                  "node_predict_to_current_time", "node_gravity") if k in cfg}
    if fields.get("use_attitude") and log.attitude is None:
        raise CLIError("--params: the tuned node fuses the IMU's orientation; the log has no /imu/attitude")
    config = EkfConfig(contact=args.contact, motion="ros", node=True, **fields)
    att = log.valid_data("attitude") if (log.attitude is not None and export.get("orientation_in_messages", True)) \
        else None
    P0x = export.get("initial_estimate_covariance")

    def node_runner(c, p, inputs, x0, P0):
        if att is not None:
            inputs = inputs._replace(attitude=jnp.asarray(att, inputs.accel.dtype))
        if P0x is not None:
            P0 = jnp.broadcast_to(jnp.asarray(np.asarray(P0x, float), P0.dtype), P0.shape)
        return runner(c, p, with_node_schedule(c, inputs), x0, P0)

    return config, node_runner


__all__ = ["register"]
