"""``cio evaluate``: score CIO against the IMU-only baseline on a log.

    cio evaluate LOG.h5 [--estimator ins|ekf] [--start align|truth]
                 [--events auto|truth|detector|none] [--when after|end|onset] [--delay S]
                 [--ground on|off] [--wheel] [--normal-std MS] [--accel-limit A] [--gyro-limit W]
                 INS only: [--aid none|tilt|tilt+heading] [--aid-rate HZ]
                 EKF only: [--preset measured|ahrs] [--contact normal|parallel] [--motion rigid|ros]
                           [--attitude auto|on|off] [--bias] [--params tuned.json]
                 [--episodes N] [--json] [--plot DIR]

The estimator (``--estimator``): ``ins`` (default) is the strapdown error-state INS
(the IMU as the input; collision, ground and wheel updates; biases estimated);
``ekf`` is the robot_localization-family rigid-body filter (``--motion ros`` for
robot_localization's model; the model ``cio tune`` tunes and exports), in its
evaluation preset (``--preset``): ``measured`` (default: its own attitude from the
gyro, bias states, Q on the rate and acceleration states measured from the log's
IMU, the AHRS an aid at 1 Hz) or ``ahrs`` (the previous preset: the AHRS attitude
removes gravity at every sample, robot_localization's default Q).  The start
(``--start``, both estimators): ``align`` (default: the start-up alignment from the
IMU alone, no truth used) or ``truth`` (the truth, or the reference, at the first
sample: a study protocol).  With the aligned start on a log with truth, the
truth-start figures are reported beside (JSON: ``truth_start``).

Scores against truth (position, velocity, quat) or, on a logged flight without
truth, against the log's reference trajectory (``/reference``: motion capture or
the flight stack's own estimate, imported through the mapping), labelled "vs
reference (source)".  Collision updates come from ``--events``: ``truth``
(/truth/in_collision and /truth/normal), ``detector`` (the project's observers +
detector (8) on the log), ``none`` (no collision updates: CIO equals IMU-only), or
``auto`` (default: the detector when the log has what it needs, else truth when
the log has collision truth, else none).  ``--when`` picks the update samples (default
``after``: each sample following an in-contact sample).  Both estimators use the 1-D
normal update with the measured σ_n and the rolling ground-contact constraint;
``--wheel`` adds wheel odometry in rolling mode (CIO only: the IMU-only baseline never
gets it).  Prints velocity RMSE (overall, per mode, within 1 s after collision
updates, over the last 10 %), drift rate and NEES/NIS against 95 % chi-square
bounds for CIO and IMU-only; ``--plot DIR`` writes figures like the paper's Fig. 10,
11 and 14 plus drift and NEES.  Runs in float64 unless ``--float32``.  See
docs/ekf.md.
"""

from __future__ import annotations

import argparse

import dataclasses
import json
import sys

from cio_jax.cli._common import check_rotors, check_time, load_vehicle, print_json, read_log_selected
from cio_jax.cli._options import (add_episodes, add_plot, add_precision, apply_precision, add_quiet, add_vehicle,
                                  fmt_metric, input_file, nonneg_float, positive_float, positive_upto, progress)
from cio_jax.errors import CLIError
from cio_jax.pipeline import (EvaluateOptions, EvaluateResult, FilterOptions, check_delay, default_start,
                              evaluate_filter, score_target, tuned_ins_config)
from cio_jax.tuning import INS_FORMAT, load_ins_params, load_params


def register(subparsers) -> None:
    """Add ``cio evaluate`` to the CLI.

    Args:
        subparsers: the ``cio`` parser's subparsers.
    """
    p = subparsers.add_parser(
        "evaluate",
        help="CIO vs IMU-only (strapdown INS by default): velocity RMSE, drift, NEES/NIS (paper Fig. 10, 11, 14)",
        description=__doc__.split("\n")[0] + "  See docs/ekf.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("log", metavar="LOG.h5", type=input_file,
                   help="flight log (cio_jax.flightlog schema) with truth or a /reference trajectory")
    p.add_argument("--estimator", choices=("ins", "ekf"), default=None,
                   help="ins: the strapdown error-state INS (default); ekf: the robot_localization-family "
                        "rigid-body filter (the default with --params, which holds that filter's parameters)")
    p.add_argument("--start", choices=("align", "truth"), default=None,
                   help="initial state: align = the start-up alignment from the IMU alone (no truth; default), "
                        "truth = the truth (or reference) at the first sample (a study protocol)")
    p.add_argument("--preset", choices=("measured", "ahrs"), default=None,
                   help="EKF only: measured (default) = own attitude from the gyro, bias states, Q on the rate and "
                        "acceleration states measured from the log's IMU, the AHRS an aid at 1 Hz; ahrs = the "
                        "previous preset (the AHRS attitude removes gravity at every sample, robot_localization's "
                        "default Q; the preset of --params)")
    p.add_argument("--aid", choices=("none", "tilt", "tilt+heading"), default=None,
                   help="INS only: fuse the log's AHRS attitude as a tilt (and heading) aid (default: none)")
    p.add_argument("--aid-rate", type=positive_float, default=None, metavar="HZ",
                   help="INS only: rate of the attitude aid [Hz] (default: 1)")
    p.add_argument("--events", choices=("auto", "truth", "detector", "none"), default="auto",
                   help="collision source: auto = the detector when the log has what it needs, else truth when "
                        "present, else none (no collision updates)")
    p.add_argument("--when", choices=("after", "end", "onset"), default="after",
                   help="which samples of a contact get the pseudo-measurement")
    p.add_argument("--delay", type=nonneg_float, default=0.0, metavar="S",
                   help="apply each collision update S seconds later (lets an unsaturated impact "
                        "spike pass through the acceleration state first; see docs/ekf.md)")
    p.add_argument("--contact", choices=("normal", "parallel"), default=None,
                   help="EKF only (the INS has the normal update); default normal.  normal: 1-D N^T v = 0 with the measured sigma_n; parallel: the paper's 3-D update "
                        "(14, 15), overconfident")
    p.add_argument("--motion", choices=("rigid", "ros"), default=None,
                   help="EKF only; default rigid.  rigid: v' = a - w x v (body-frame kinematics); ros: robot_localization's model (no w x v)")
    p.add_argument("--bias", action="store_true", default=None,
                   help="EKF only (the INS always estimates the biases): add accelerometer and gyro bias states "
                        "(21-state filter; always on in --preset measured)")
    p.add_argument("--wheel", action="store_true",
                   help="fuse wheel odometry r(gamma_y + omega) in rolling mode (gated by the detector)")
    p.add_argument("--ground", choices=("on", "off"), default="on",
                   help="rolling ground-contact constraint (no velocity along the axle or off the ground)")
    p.add_argument("--normal-std", type=positive_upto(1e3, "m/s"), default=None, metavar="MS",
                   help="sigma_n of the 1-D normal update [m/s] (default: the measured value, docs/ekf.md)")
    p.add_argument("--attitude", choices=("auto", "on", "off"), default=None,
                   help="EKF only (the INS's AHRS option is --aid): fuse /imu/attitude (default auto: when the log "
                        "has it; at 1 Hz as an aid in --preset measured, every sample in --preset ahrs)")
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
                   help="filter parameters from `cio tune`: its provenance JSON of robot_localization's model "
                        "(the EKF's), or with --estimator ins the INS's JSON of `cio tune --estimator ins` (the "
                        "estimator follows the file when not given); see docs/tuning.md")
    p.set_defaults(func=run)


#: options of one estimator only: (dest, flag, the estimator it belongs to, why not the other)
_ONLY = (("motion", "--motion", "ekf", "the INS has no motion model choice: it integrates the IMU"),
         ("bias", "--bias", "ekf", "the INS always estimates the accelerometer and gyro biases"),
         ("attitude", "--attitude", "ekf", "the INS's AHRS option is --aid"),
         ("preset", "--preset", "ekf", "the INS has no presets: its noise is the IMU's"),
         ("aid", "--aid", "ins", "the EKF's AHRS option is --attitude"),
         ("aid_rate", "--aid-rate", "ins", "the EKF's AHRS option is --attitude"))


def check_estimator_options(args) -> None:
    """Resolve ``--estimator`` (ins; ekf when ``--params`` names a tuned robot_localization filter and
    no estimator is given), then one line naming an option given with the estimator it does not
    apply to.

    Args:
        args: the parsed arguments (``estimator`` and ``preset`` are set in place).

    Raises:
        CLIError: an option of the other estimator, or ``--params`` of the other estimator.
    """
    if args.estimator is None:
        args.estimator = "ekf" if args.params is not None and not _is_ins_params(args.params) else "ins"
    for dest, flag, owner, why in _ONLY:
        if getattr(args, dest) is not None and args.estimator != owner:
            raise CLIError(f"{flag}: applies to --estimator {owner} only ({why}); drop it or add "
                           f"--estimator {owner}")
    if args.estimator == "ekf" and args.params is not None:
        if _is_ins_params(args.params):
            raise CLIError(f"--params: {args.params} holds the INS's parameters (cio tune --estimator ins); use it "
                           "with --estimator ins")
        if args.preset == "measured":
            raise CLIError("--preset measured: --params holds a tuned robot_localization filter, which runs in "
                           "--preset ahrs (the preset it was tuned in); drop --preset or --params")
        args.preset = "ahrs"
    if args.estimator == "ins" and args.contact == "parallel":
        raise CLIError("--contact parallel: applies to --estimator ekf only (the INS has the 1-D normal update); "
                       "drop it or add --estimator ekf")


def _is_ins_params(path) -> bool:
    """Whether ``path`` is the INS's export (``cio tune --estimator ins``); False for anything
    else (the EKF's loader then names what is wrong with it)."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == INS_FORMAT


def _load_tuned(path, base):
    """``cio tune``'s parameters over ``base`` plus the provenance's ``export`` record (empty if none)."""
    params, P0, cfg = load_params(path, base=base)
    try:
        with open(path) as f:
            export = json.load(f).get("export") or {}
    except (OSError, ValueError):
        export = {}
    return params, P0, cfg or {}, export


def run(args) -> int:
    """``cio evaluate``: check the options against the log, evaluate (``evaluate_filter``), render.

    Args:
        args: the parsed arguments.

    Returns:
        The exit status (0).
    """
    check_estimator_options(args)
    dtype = apply_precision(args)
    log = read_log_selected(args.log, args.episodes)
    check_time(log, "cio evaluate")
    check_delay(log, args.delay)
    target = score_target(log)   # what it scores against: a one-line error before anything compiles
    filt = FilterOptions(estimator=args.estimator, preset=args.preset, attitude=args.attitude, motion=args.motion,
                         contact=args.contact, bias=bool(args.bias), ground=args.ground == "on", wheel=args.wheel,
                         normal_std=args.normal_std, accel_limit=args.accel_limit, gyro_limit=args.gyro_limit,
                         aid=args.aid, aid_rate_hz=args.aid_rate,
                         tuned_ekf=(lambda base: _load_tuned(args.params, base)) if args.params else None)
    # --params scores a tuned/exported robot_localization filter as before: from the truth (or reference)
    # start; the INS's tuned file was tuned from the alignment, and is scored from it
    start = default_start(filt, args.start)
    if start == "truth" and target.kind != "truth" and args.estimator == "ins":
        raise CLIError("--start truth: the log has no truth (/truth/position, velocity, quat); the default "
                       "--start align needs none")
    if args.vehicle:
        cfg, _ = load_vehicle(args.vehicle, log, args, "cio evaluate")
        check_rotors(cfg, log)
        log = log.replace(vehicle_toml=cfg.to_toml())
    elif log.vehicle_toml:
        check_rotors(log.vehicle(), log, "/@vehicle_toml")
    for bad, what in ((args.attitude == "on" and log.attitude is None, "--attitude on: the log has no /imu/attitude"),
                      (args.aid not in (None, "none") and log.attitude is None,
                       f"--aid {args.aid}: the log has no /imu/attitude"),
                      (args.wheel and log.encoder_counts is None, "--wheel: the log has no /encoder/counts")):
        if bad:
            raise CLIError(what)
    if args.params and args.estimator == "ins":
        params, doc = load_ins_params(args.params, dtype=dtype)
        cfg = tuned_ins_config(doc)
        for key, now in (("ground", args.ground == "on"), ("wheel", bool(args.wheel))):
            if key in cfg and bool(cfg[key]) != now:
                print(f"cio evaluate: notice: --params {args.params} was tuned with {key} "
                      f"{'on' if cfg[key] else 'off'}, this run has it {'on' if now else 'off'}", file=sys.stderr)
        filt = dataclasses.replace(filt, tuned_ekf=None, tuned_ins=(params, doc))
    runs = 2 if start == "align" and target.kind == "truth" else 1
    with progress(runs, "evaluate (compiles first)", args, unit="run") as bar:
        res = evaluate_filter(log, filt, EvaluateOptions(start=start, events=args.events, when=args.when,
                                                         delay_s=args.delay), dtype=dtype, plot_dir=args.plot)
        bar.update(runs)
    render(res, args, log)
    return 0


def render(res: EvaluateResult, args, log) -> None:
    """Print the result: its JSON (``--json``) or the table of CIO against IMU only.

    Args:
        res: the ``EvaluateResult``.
        args: the parsed arguments (``json``, ``log``, ``events``).
        log: the FlightLog evaluated (its vehicle names the ground mode).
    """
    m = res.metrics
    if args.json:
        print_json(res, reasons=res.NULL_REASONS)
        return
    print(f"{args.log}: {m['n_episodes']} episodes x {m['n_steps']} samples, events from {m['events']}, "
          f"contact model {m['contact_model']}, {m['n_collision_updates_cio']} collision updates")
    if args.events == "auto" and m.get("events_reason", "").startswith("auto: the detector cannot"):
        print(f"events: {m['events_reason']}")
    ref = "reference_source" in m
    if ref:
        comps = ", ".join(m["reference_components"])
        print(f"scored against the reference: {m['reference_source']} (not ground truth), velocity in the "
              f"{m['reference_frame']} frame, components {comps}; {m['n_scored_samples']} samples with a reference")
    vs = " vs reference" if ref else ""
    if m["estimator"] == "ins":
        aid = m["attitude_aid"]
        aid_s = "none" if aid == "none" else f"{aid} at {m['attitude_aid_rate_hz']:g} Hz"
        print(f"estimator: strapdown INS (error-state EKF, IMU as the input, biases estimated), attitude aid "
              f"{aid_s}, ground constraint {'on' if m['ground_constraint'] else 'off'}, "
              f"wheel odometry {'on (CIO only)' if m['wheel_odometry'] else 'off'}")
    else:
        rate = m.get("attitude_rate_hz")
        att_s = ("not fused" if not m["attitude_fused"] else "fused every sample" if rate is None
                 else f"an aid at {rate:g} Hz")
        pq = m.get("process_noise_measured")
        q_s = "" if pq is None else (" (Q rate " + "/".join(f"{v:.2g}" for v in pq["q_rate"]) + ", accel "
                                     + "/".join(f"{v:.2g}" for v in pq["q_accel"]) + " from the IMU)")
        print(f"estimator: robot_localization-family EKF, preset {m['preset']}{q_s}, motion {m['motion']}, AHRS "
              f"attitude {att_s}, bias states {'on' if m['bias_states'] else 'off'}, "
              f"ground constraint {'on' if m['ground_constraint'] else 'off'}, "
              f"wheel odometry {'on (CIO only)' if m['wheel_odometry'] else 'off'}")
    print(f"start: {m['initial_state']}")
    note = (m.get("alignment") or {}).get("message") or m.get("alignment_message")
    if note:
        print(note)
    ts = m.get("truth_start")
    w = 40
    if ts is not None:
        print(f"{'':{w}s}{'aligned start (default)':>20s}{'truth start (study)':>21s}")
        print(f"{'':{w}s}{'CIO':>10s}{'IMU only':>10s} {'CIO':>10s}{'IMU only':>10s}")
    else:
        print(f"{'':{w}s}{'CIO':>10s}{'IMU only':>10s}")
    rows = [(f"velocity RMSE{vs} [m/s]", "vel_rmse"), ("  within 1 s after collisions", "vel_rmse_after_collision"),
            ("  last 10 % of the run", "vel_rmse_final"), (f"drift rate{vs} [m/s per s]", "vel_drift_rate"),
            ("velocity NEES (mean, 3 dof)", "vel_nees_mean"), ("  fraction inside 95 % bounds", "vel_nees_inside"),
            ("tilt error RMS [deg]", "tilt_rms_deg")]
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

    def beside(get, why):
        if ts is None:
            return ""
        return f" {cell(get(ts, 'cio'), why):>10s}{cell(get(ts, 'imu'), why):>10s}"

    for label, key in rows:
        if f"{key}_cio" not in m:
            continue
        a, b = m.get(f"{key}_cio"), m.get(f"{key}_imu")
        why = reasons.get(key, "undefined")
        print(f"{label:{w}s}{cell(a, why):>10s}{cell(b, why):>10s}"
              + beside(lambda d, t, k=key: d.get(f"{k}_{t}"), why))
    wheelless = bool(log.vehicle_toml) and not log.vehicle().has_wheels   # /mode 1 = on the ground
    for mode in ("flying", "rolling"):
        if mode in m:
            mm = m[mode]
            name = "on the ground" if mode == "rolling" and wheelless else mode
            print(f"{name + ' velocity RMSE' + vs:{w}s}{cell(mm['vel_rmse_cio'], 'no samples'):>10s}"
                  f"{cell(mm['vel_rmse_imu'], 'no samples'):>10s}"
                  + beside(lambda d, t, md=mode: d.get(md, {}).get(f"vel_rmse_{t}"), "no samples"))
    for i, note in enumerate(footnotes, 1):
        print(f"  [{i}] n/a ({note})")
    if ref:
        print("  (no NEES against a reference: it is not ground truth)")
    if "vel_nees_bounds" in m:
        lo, hi = m["vel_nees_bounds"]
        print(f"NEES 95 % bounds for the average of {m['n_episodes']} episodes: [{lo:.3f}, {hi:.3f}]")
    for p in m.get("plots", []):
        print("wrote", p)


__all__ = ["register"]
