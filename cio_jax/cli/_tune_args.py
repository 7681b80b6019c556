"""``cio tune``'s flags of the two estimators (``cio_jax.cli.args.tune`` registers them
and checks their combinations)."""

from __future__ import annotations

from cio_jax.cli._counts import count
from cio_jax.cli._inputs import text_file
from cio_jax.cli._numbers import positive_float, probability

#: options of one estimator only: (dest, flag, the estimator, why not the other)
ONLY = (("attitude", "--attitude", "ekf", "the INS's AHRS option is --aid"),
        ("contact", "--contact", "ekf", "the INS has the 1-D normal update"),
        ("layout", "--layout", "ekf", "the INS is exported as our JSON, not robot_localization's YAML"),
        ("init", "--init", "ekf", "cio noise's JSON holds the EKF's R and Q"),
        ("aid", "--aid", "ins", "the EKF's AHRS option is --attitude"),
        ("aid_rate", "--aid-rate", "ins", "the EKF's AHRS option is --attitude"),
        ("ground", "--ground", "ins", "the EKF's options are --ekf KEY=VALUE"),
        ("wheel", "--wheel", "ins", "the EKF's options are --ekf KEY=VALUE"))


def add_estimator_options(p) -> None:
    """The estimator, loss, parameterisation, optimiser and filter flags."""
    p.add_argument("--estimator", choices=("ekf", "ins"), default="ekf",
                   help="ekf: robot_localization's model, exported as its YAML (default); ins: the strapdown "
                        "INS of cio evaluate, its noise exported as our JSON for cio evaluate --estimator ins "
                        "--params (docs/tuning.md)")
    p.add_argument("--loss", choices=("auto", "nll", "truth-nll", "mse", "nees", "nis"), default="auto",
                   help="auto: mse (covariance scale then calibrated) when the log has /truth velocity, else nll; "
                        "nll: innovation likelihood (no truth); truth-nll, mse, nees: need /truth; nis: consistency")
    p.add_argument("--tune", default=None, metavar="NAMES",
                   help="comma-separated; ekf: Q, R_gyro, R_accel, R_attitude, R_contact, var_normal, P0 (default "
                        "Q,R_gyro,R_accel); ins: accel_density, gyro_density, accel_bias_rw, gyro_bias_rw, "
                        "normal_std, ground_lateral_std, ground_vertical_std, wheel_std, aid_tilt_std, aid_yaw_std "
                        "(default: all but wheel_std and aid_yaw_std)")
    p.add_argument("--q-form", choices=("diag", "chol"), default="diag",
                   help="Q as a log-diagonal or per-3x3-block Cholesky factor")
    p.add_argument("--r-form", choices=("diag", "chol"), default="diag", help="R_* likewise")
    p.add_argument("--validation", type=probability, default=0.2, metavar="F", help="held-out fraction of episodes")
    p.add_argument("--steps", type=count(1), default=200, metavar="N", help="optimiser steps (at most)")
    p.add_argument("--batch", type=count(1), default=32, metavar="E", help="episodes per Adam minibatch")
    p.add_argument("--lr", type=positive_float, default=0.05, help="Adam peak learning rate (cosine decay), on log-variances")
    p.add_argument("--optimizer", choices=("adam", "lbfgs"), default="adam",
                   help="adam: minibatches; lbfgs: the whole training set each step")
    p.add_argument("--polish", type=count(0), default=0, metavar="N",
                   help="with adam: then up to N L-BFGS steps on the whole training set from Adam's best "
                        "(docs/tuning.md)")
    p.add_argument("--eval-every", type=count(1), default=10, metavar="K", help="validation every K steps")
    p.add_argument("--patience", type=count(1), default=5, metavar="P",
                   help="early stop after P validations without improvement")
    p.add_argument("--segment", type=count(1), default=100, metavar="S",
                   help="jax.checkpoint segment length in steps (memory ~ T/S + S filter states)")
    p.add_argument("--gradient", choices=("auto", "crops", "full"), default="auto",
                   help="auto: each Adam step's gradient from short time crops of episodes of 4000+ samples, "
                        "else through whole episodes; full: always whole episodes (docs/tuning.md)")
    p.add_argument("--init", metavar="noise.json", type=text_file, default=None,
                   help="start from `cio noise`'s R_gyro and R_accel, with Q's rate and acceleration entries "
                        "raised to its lower bounds where the defaults are below them")
    p.add_argument("--contact", choices=("normal", "parallel", "none"), default=None,
                   help="collision pseudo-measurement of the tuned filter (default: normal; none with --out, "
                        "robot_localization having no input for it)")
    p.add_argument("--attitude", choices=("auto", "on", "off"), default=None,
                   help="ekf: fuse /imu/attitude (default auto: when the log has it)")
    p.add_argument("--aid", choices=("auto", "none", "tilt", "tilt+heading"), default=None,
                   help="ins: the AHRS attitude aid (default auto: tilt when the log has /imu/attitude, as cio "
                        "evaluate)")
    p.add_argument("--aid-rate", type=positive_float, default=None, metavar="HZ",
                   help="ins: rate of the attitude aid [Hz] (default: 1, as cio evaluate)")
    p.add_argument("--ground", choices=("on", "off"), default=None,
                   help="ins: the rolling ground-contact constraint (default on, as cio evaluate)")
    p.add_argument("--wheel", action="store_true", default=None,
                   help="ins: fuse wheel odometry in rolling mode (as cio evaluate --wheel)")
    p.add_argument("--no-hold", action="store_true",
                   help="tune every listed parameter even where the data cannot inform or separate it "
                        "(identifiability still reported; the status is then 'unidentifiable')")
    p.add_argument("--events", choices=("auto", "truth", "detector", "none"), default="auto",
                   help="collision source (as cio evaluate): auto = the detector when the log has what it needs, "
                        "else collision truth when present, else none")
    p.add_argument("--ekf", action="append", default=[], metavar="KEY=VALUE",
                   help="any other static EkfConfig option (repeatable), e.g. --ekf gravity_coupling=true")
