"""``cio tune``'s flags of the two estimators, the ``--ekf KEY=VALUE`` parser and the
text report (``cio_jax.cli.tune`` registers and runs)."""

from __future__ import annotations

from cio_jax.cli._fields import flag_for
from cio_jax.cli._options import count, fmt_metric, positive_float, probability, text_file
from cio_jax.ekf import EkfConfig
from cio_jax.errors import CLIError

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


def value_error(e, command: str):
    """A library error about an option's value as the CLI prints it (``--loss truth-nll:
    detail``); the error itself when it names no value."""
    if getattr(e, "value", None) is None:
        return e
    return CLIError(f"{flag_for(e.field, command)} {e.value}: {e.detail}")


def _coerce(key: str, text: str, default):
    if isinstance(default, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise CLIError(f"--ekf {key}: expected true or false, got {text!r}")
    for typ in (int, float):
        if isinstance(default, typ):
            try:
                return typ(text)
            except ValueError:
                raise CLIError(f"--ekf {key}: expected {typ.__name__}, got {text!r}") from None
    return text


def ekf_overrides(pairs) -> dict:
    """``KEY=VALUE`` strings → ``EkfConfig`` fields (types from the defaults), in order."""
    defaults = EkfConfig()
    out: dict = {}
    for item in pairs:
        if "=" not in item:
            raise CLIError(f"--ekf: expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip().replace("-", "_")
        if k not in EkfConfig._fields:
            raise CLIError(f"--ekf {k}: not an EkfConfig option (expected one of {', '.join(EkfConfig._fields)})")
        out.pop(k, None)
        out[k] = _coerce(k, v.strip(), getattr(defaults, k))
    return out


def _f4(v) -> str:
    return fmt_metric(v, ".4g", "undefined").replace(" (undefined)", "")


def _identifiability(ident: dict) -> None:
    print(f"  status: {ident['status']}"
          + {"converged": " (a minimum, every tuned parameter informed and separable)",
             "not-converged": " (the validation loss was still improving at the step limit, or the loss is not at "
                              "a minimum: more --steps)",
             "unidentifiable": " (a pair the data cannot separate is tuned: --no-hold)"}[ident["status"]])
    for n, hd in ident["held"].items():
        print(f"  held at its default: {n} = {hd['value']:.4g} ({hd['why']}; docs/tuning.md, \"Identifiability\")")
    an = ident["analysis"]
    cond = an["condition_number"]
    cond = "undefined (not at a minimum)" if cond is None or not cond < float("inf") else f"{cond:.3g}"
    print(f"  information: condition number {cond} over {len(an['names'])} parameter(s)")
    for p in an["collinear"]:
        rho = "" if p["rho"] is None else f", rho {p['rho']:+.4f}"
        print(f"  not separable: {p['pair'][0]} and {p['pair'][1]} ({p['rule']}{rho})")


def render(report, files) -> None:
    """The text report of ``cio tune`` (both estimators)."""
    out, res, ins = report.summary, report.result, report.estimator == "ins"
    m_tuned, m_def = report.metrics["tuned"], report.metrics["default"]
    window = out["window"]
    print(f"{out['log']}: tuned {'the INS' + chr(39) + 's ' if ins else ''}{','.join(out['tuned'])} by "
          f"{out['optimizer']} on loss {out['loss']}: {out['n_train']} training / {out['n_validation']} validation "
          f"{'episodes' if window is None else 'windows of %.3g s' % window['window_s']}, "
          f"{res.n_steps_run} steps{' (early stop)' if res.stopped_early else ''}, best at step {res.best_step}, "
          f"{res.wall_s:.1f} s" + (f"; events from {out['events']}" if ins else ""))
    if not ins and out["loss_against"].startswith("reference"):
        print(f"  mse vs {out['loss_against']} (not ground truth)")
    _identifiability(report.ident)
    print(f"  loss: training {_f4(out['loss_train_initial'])} -> {_f4(out['loss_train'])}, "
          f"validation {_f4(out['loss_validation_initial'])} -> {_f4(out['loss_validation'])}")
    if ins:
        print(f"  {'parameter':24s}{'default':>12s}{'tuned':>12s}")
        for n in out["tuned"]:
            print(f"  {n:24s}{out['defaults'][n]:12.4g}{out['values'][n]:12.4g}")
    print(f"  on the {out['metrics_on']} episodes          default     tuned")
    vel = ("world velocity RMSE" if ins else "velocity RMSE") + (" vs reference" if report.vs_reference else "")
    for label, a, b in (("innovation NLL / measurement", m_def["nll"], m_tuned["nll"]),
                        ("NIS per dof (1 = consistent)", m_def["nis_per_dof"], m_tuned["nis_per_dof"]),
                        (vel + " [m/s]", m_def.get("vel_rmse"), m_tuned.get("vel_rmse")),
                        ("ANEES (velocity, 3 dof)" if ins else "ANEES", m_def.get("anees"), m_tuned.get("anees"))):
        if label.startswith("ANEES") and not report.has_truth:
            continue   # no NEES against a reference (it is not ground truth)
        print(f"  {label:34s}{_f4(a):>10s}{_f4(b):>10s}")
    if not ins and out["anees_bounds"]:
        lo, hi = out["anees_bounds"]
        print(f"  ANEES over {out['anees_dof']} states; 95 % bounds for the average of {report.n_held} episodes: "
              f"[{lo:.3g}, {hi:.3g}]")
    for p in files:
        print("wrote", p)
