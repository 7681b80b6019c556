"""``cio evaluate``: score CIO against the IMU-only baseline on a log.

``--estimator ins`` (default: the strapdown error-state INS, the IMU as the input, biases estimated) or ``ekf``
(the robot_localization-family filter, ``--preset measured|ahrs``), from ``--start align`` (default: the IMU's
start-up alignment; truth-start figures beside on a log with truth) or ``truth``.  Scores against truth or, on a
logged flight, the log's ``/reference`` trajectory; collision updates from ``--events auto|truth|detector|none``.
Prints velocity RMSE (overall, per mode, after collision updates, last 10 %), drift rate, NEES/NIS against 95 %
chi-square bounds; ``--plot DIR`` writes figures like the paper's Fig. 10, 11 and 14.  The work is
``cio_jax.pipeline.evaluate_filter`` and ``evaluation_text``; this module checks options, runs and renders.
See docs/ekf.md.
"""

from __future__ import annotations

import argparse

from cio_jax.cli._adders import add_episodes, add_plot, add_precision, add_quiet, add_vehicle
from cio_jax.cli._drag_args import add_drag, add_drag_mu
from cio_jax.cli._inputs import input_file, json_object
from cio_jax.cli._names import INS_FORMAT
from cio_jax.cli._numbers import nonneg_float, positive_float, positive_upto
from cio_jax.cli._parser import Command
from cio_jax.errors import CLIError


def register(subparsers) -> None:
    """Add ``cio evaluate`` to the CLI.

    Args:
        subparsers: the ``cio`` parser's subparsers.
    """
    p = subparsers.add_parser(
        "evaluate", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="CIO vs IMU-only (strapdown INS by default): velocity RMSE, drift, NEES/NIS (paper Fig. 10, 11, 14)",
        description=__doc__.split("\n")[0] + "  See docs/ekf.md.")
    add = p.add_argument
    add("log", metavar="LOG.h5", type=input_file,
        help="flight log (cio_jax.flightlog schema) with truth or a /reference trajectory")
    add("--estimator", choices=("ins", "ekf"), default=None, help="ins: the strapdown error-state INS (default); ekf: "
        "the robot_localization-family rigid-body filter (the default with --params, which holds that filter's "
        "parameters)")
    add("--start", choices=("align", "truth"), default=None, help="initial state: align = the start-up alignment from "
        "the IMU alone (no truth; default), truth = the truth (or reference) at the first sample (a study protocol)")
    add("--preset", choices=("measured", "ahrs"), default=None, help="EKF only: measured (default) = own attitude from "
        "the gyro, bias states, Q on the rate and acceleration states measured from the log's IMU, the AHRS an aid at "
        "1 Hz; ahrs = the previous preset (the AHRS attitude removes gravity at every sample, robot_localization's "
        "default Q; the preset of --params)")
    add("--aid", choices=("none", "tilt", "tilt+heading"), default=None,
        help="INS only: fuse the log's AHRS attitude as a tilt (and heading) aid (default: none)")
    add("--aid-rate", type=positive_float, default=None, metavar="HZ",
        help="INS only: rate of the attitude aid [Hz] (default: 1)")
    add("--events", choices=("auto", "truth", "detector", "none"), default="auto", help="collision source: auto = the "
        "detector when the log has what it needs, else truth when present, else none (no collision updates)")
    add("--when", choices=("after", "end", "onset"), default="after",
        help="which samples of a contact get the pseudo-measurement")
    add("--delay", type=nonneg_float, default=0.0, metavar="S", help="apply each collision update S seconds later "
        "(lets an unsaturated impact spike pass through the acceleration state first; see docs/ekf.md)")
    add("--contact", choices=("normal", "parallel"), default=None, help="EKF only (the INS has the normal update); "
        "default normal.  normal: 1-D N^T v = 0 with the measured sigma_n; parallel: the paper's 3-D update "
        "(14, 15), overconfident")
    add("--motion", choices=("rigid", "ros"), default=None, help="EKF only; default rigid.  rigid: v' = a - w x v "
        "(body-frame kinematics); ros: robot_localization's model (no w x v)")
    add("--bias", action="store_true", default=None, help="EKF only (the INS always estimates the biases): add "
        "accelerometer and gyro bias states (21-state filter; always on in --preset measured)")
    add("--wheel", action="store_true",
        help="fuse wheel odometry r(gamma_y + omega) in rolling mode (gated by the detector)")
    add("--ground", choices=("on", "off"), default="on",
        help="rolling ground-contact constraint (no velocity along the axle or off the ground)")
    add("--normal-std", type=positive_upto(1e3, "m/s"), default=None, metavar="MS",
        help="sigma_n of the 1-D normal update [m/s] (default: the measured value, docs/ekf.md)")
    add("--attitude", choices=("auto", "on", "off"), default=None, help="EKF only (the INS's AHRS option is --aid): "
        "fuse /imu/attitude (default auto: when the log has it; at 1 Hz as an aid in --preset measured, every sample "
        "in --preset ahrs)")
    add("--accel-limit", type=positive_float, default=None, metavar="MS2",
        help="accelerometer saturation: samples with |a_i| >= limit are skipped")
    add("--gyro-limit", type=positive_float, default=None, metavar="RADS",
        help="gyro saturation: samples with |w_i| >= limit are skipped")
    add_drag(p, ("auto", "off", "still-air", "wind"), "INS only: drag-aided estimators (IMU + drag, CIO + drag); "
             "auto = still-air where the vehicle has a [drag] model, wind = with wind states")
    add_drag_mu(p)
    add_episodes(p, "episodes to evaluate: N, A:B, A:, :B or i,j,k (default: all; ':4' = the first four)")
    add_vehicle(p, "vehicle TOML for --events detector (default: the log's vehicle_toml); --config is an alias")
    add("--json", action="store_true", help="print the metrics as JSON (undefined metrics: null)")
    add_plot(p, "write figures into DIR")
    add_quiet(p)
    add_precision(p, what="both filters")
    add("--params", metavar="tuned.json", type=input_file, default=None, help="filter parameters from `cio tune`: its "
        "provenance JSON of robot_localization's model (the EKF's), or with --estimator ins the INS's JSON of `cio "
        "tune --estimator ins` (the estimator follows the file when not given); see docs/tuning.md")
    p.set_defaults(func=Command("evaluate", check=check))


#: options of one estimator: (dest, the value refused (None: any), the estimator it belongs to, why not the other)
_ONLY = (("motion", None, "ekf", "the INS has no motion model choice: it integrates the IMU"),
         ("bias", None, "ekf", "the INS always estimates the accelerometer and gyro biases"),
         ("attitude", None, "ekf", "the INS's AHRS option is --aid"),
         ("preset", None, "ekf", "the INS has no presets: its noise is the IMU's"),
         ("aid", None, "ins", "the EKF's AHRS option is --attitude"),
         ("aid_rate", None, "ins", "the EKF's AHRS option is --attitude"),
         ("contact", "parallel", "ekf", "the INS has the 1-D normal update"))


def check(args) -> None:
    """Resolve ``--estimator`` (ekf when ``--params`` holds a robot_localization filter, else ins) and
    ``--preset``; refuse an option (or ``--params``) of the other estimator with a CLIError."""
    ins_params = args.params is not None and json_object(args.params).get("format") == INS_FORMAT
    args.estimator = args.estimator or ("ekf" if args.params is not None and not ins_params else "ins")
    for dest, value, owner, why in _ONLY:
        given = getattr(args, dest)
        if given is not None and (value is None or given == value) and args.estimator != owner:
            flag = "--" + dest.replace("_", "-") + (f" {value}" if value else "")
            raise CLIError(f"{flag}: applies to --estimator {owner} only ({why}); drop it or add --estimator {owner}")
    if args.estimator == "ekf" and args.params is not None:
        if ins_params:
            raise CLIError(f"--params: {args.params} holds the INS's parameters (cio tune --estimator ins); use it "
                           "with --estimator ins")
        if args.preset == "measured":
            raise CLIError("--preset measured: --params holds a tuned robot_localization filter, which runs in "
                           "--preset ahrs (the preset it was tuned in); drop --preset or --params")
        args.preset = "ahrs"
