"""``cio tune``: tune the EKF's noise covariances by gradient descent, export them.

    cio tune LOG.h5 [--loss nll|truth-nll|mse|nees|nis] [--tune Q,R_accel,...]
             [--validation 0.2] [--steps N] [--init noise.json] [--out tuned.yaml]
             [--layout ros2|ros1] [--json] [--plot DIR]

Backpropagates through the EKF (``cio_jax.tuning``) with optax and keeps the
parameters with the best held-out validation loss.  ``--loss nll`` (default)
needs no truth (innovation likelihood); ``truth-nll``, ``mse``, ``nees`` need
/truth.  ``--out X.yaml`` writes robot_localization parameters (ROS 2 or ROS 1
layout) and ``X.json`` beside it: every tuned value, the loss, the split, the
data's hash, the package versions and the node version targeted; ``cio evaluate
LOG.h5 --params X.json`` reads it.  With ``--out`` the tuned filter is
robot_localization's node (``EkfConfig(node=True)``: what the node does with the
YAML; ``--ekf node=false`` for the plain filter) without collision updates
(the node has no input for them) unless ``--contact`` is given; the export's
warnings (where the node cannot reproduce the tuned filter) go to stderr.  Runs in float64 unless ``--float32``.  See docs/tuning.md.

``--estimator ins``: the strapdown INS of ``cio evaluate`` instead (its IMU noise
densities and bias random walks, the σ of its collision, ground, wheel and aid
updates, in log space), with the identifiability rule at the solution (parameters the
data cannot inform or separate held at their defaults, a status word), exported with
``--out X.json`` as our JSON for ``cio evaluate --estimator ins --params X.json``.
"""

from __future__ import annotations

import argparse
import json
import os

from cio_jax.cli._options import add_episodes, add_precision, apply_precision, count, input_file, output_file, plot_dir, positive_float, probability, seed, text_file
from cio_jax.errors import CLIError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune", help="tune Q, R and collision noise by gradient descent; export robot_localization YAML",
        description=__doc__.split("\n")[0] + "  See docs/tuning.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (cio_jax.flightlog schema)")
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
    add_episodes(p, "episodes of the log to tune on (then split into training / validation): N, A:B, A:, :B or "
                    "i,j,k (default: all)")
    p.add_argument("--window", type=positive_float, default=None, metavar="SECONDS",
                   help="cut every episode into consecutive windows of this length, each an episode of its own "
                        "(the remainder dropped), so that one long flight gives training and validation episodes "
                        "(default: off)")
    p.add_argument("--seed", type=seed, default=0, help="split and minibatch seed")
    add_precision(p, what="the filter and its gradients")
    p.add_argument("--out", metavar="tuned.yaml", type=output_file(".yaml", ".yml", ".json"), default=None,
                   help="ekf: write robot_localization YAML here and the provenance JSON beside it (.json); "
                        "ins: write the tuned INS parameters with their provenance here (.json)")
    p.add_argument("--layout", choices=("ros2", "ros1"), default=None, help="ekf: YAML layout (default ros2)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress report (a bar on a terminal, else a line every 10 s)")
    p.add_argument("--plot", metavar="DIR", type=plot_dir, default=None, help="write the train/validation curves into DIR")
    p.set_defaults(func=_run)


#: options of one estimator only: (dest, flag, the estimator, why not the other)
_ONLY = (("attitude", "--attitude", "ekf", "the INS's AHRS option is --aid"),
         ("contact", "--contact", "ekf", "the INS has the 1-D normal update"),
         ("layout", "--layout", "ekf", "the INS is exported as our JSON, not robot_localization's YAML"),
         ("init", "--init", "ekf", "cio noise's JSON holds the EKF's R and Q"),
         ("aid", "--aid", "ins", "the EKF's AHRS option is --attitude"),
         ("aid_rate", "--aid-rate", "ins", "the EKF's AHRS option is --attitude"),
         ("ground", "--ground", "ins", "the EKF's options are --ekf KEY=VALUE"),
         ("wheel", "--wheel", "ins", "the EKF's options are --ekf KEY=VALUE"))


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


def ekf_config(pairs, **fixed):
    """EkfConfig from fixed fields plus ``KEY=VALUE`` strings (types from the defaults)."""
    from cio_jax.ekf import EkfConfig

    cfg = EkfConfig(**{k: v for k, v in fixed.items() if k in EkfConfig._fields})
    defaults = EkfConfig()
    for item in pairs:
        if "=" not in item:
            raise CLIError(f"--ekf: expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip().replace("-", "_")
        if k not in EkfConfig._fields:
            raise CLIError(f"--ekf {k}: not an EkfConfig option (expected one of {', '.join(EkfConfig._fields)})")
        cfg = cfg._replace(**{k: _coerce(k, v.strip(), getattr(defaults, k))})
    return cfg


def read_windowed(args):
    """The log with ``--episodes`` applied and, with ``--window``, cut into windows:
    ``(FlightLog, window record or None)``."""
    import numpy as np

    from cio_jax.cli._common import read_log_selected

    log = read_log_selected(args.log, args.episodes)   # the shared selection syntax (docs/cli.md)
    window = None
    if args.window is not None:
        dts = np.diff(np.asarray(log.time), axis=-1)
        dt = float(np.median(dts)) if dts.size else float("nan")
        if dts.size and log.n_episodes > 1:
            per = np.median(dts, axis=-1)
            if not np.all(np.abs(per - dt) <= 0.02 * dt):
                raise CLIError(f"--window: the episodes are sampled at different rates (median intervals "
                               f"{per.min():.4g}-{per.max():.4g} s); a window of samples would span different "
                               "times: select episodes of one rate (--episodes)")
        n_win = int(round(args.window / dt)) if np.isfinite(dt) and dt > 0 else 0
        if n_win < 2 or n_win > log.n_steps:
            raise CLIError(f"--window {args.window:g}: expected between 2 samples ({2 * dt:.3g} s) and the log's "
                           f"length ({log.n_steps} samples, {log.n_steps * dt:.4g} s) at its {dt:.3g} s sampling")
        T_src = log.n_steps
        log = log.windows(n_win)
        window = {"window_s": n_win * dt, "window_samples": n_win, "n_windows": log.n_episodes,
                  "dropped_samples_per_episode": T_src % n_win}
    return log, window


def _run(args) -> int:
    import numpy as np

    from cio_jax.cli._common import print_json
    from cio_jax.cli._options import progress
    from cio_jax.cli._tune_ins import ident_summary, print_identifiability

    dtype = apply_precision(args)
    import jax.numpy as jnp

    from cio_jax.ekf import default_params, ros_yaml
    from cio_jax.tuning import (
        NonFiniteLoss, Spec, auto_loss, data_from_log, data_hash, pad_time, evaluate_params, params_from_noise,
        plot_history,
        provenance, tune,
    )

    for flag, v, lo in (("--steps", args.steps, 1), ("--batch", args.batch, 1), ("--eval-every", args.eval_every, 1),
                        ("--patience", args.patience, 1), ("--segment", args.segment, 0)):
        if v < lo:
            raise CLIError(f"{flag}: expected an integer >= {lo}, got {v}")
    if not (np.isfinite(args.lr) and args.lr > 0):
        raise CLIError(f"--lr: expected a finite number > 0, got {args.lr}")
    for dest, flag, owner, why in _ONLY:
        if getattr(args, dest) is not None and args.estimator != owner:
            raise CLIError(f"{flag}: applies to --estimator {owner} only ({why}); drop it or add --estimator {owner}")
    if args.estimator == "ins":
        from cio_jax.cli._tune_ins import run_ins

        return run_ins(args)
    args.attitude = args.attitude or "auto"
    args.layout = args.layout or "ros2"
    args.tune = args.tune or "Q,R_gyro,R_accel"
    if args.out and not args.out.endswith((".yaml", ".yml")):
        raise CLIError(f"--out: expected a .yaml path (the .json is written beside it; a .json --out is the "
                       f"INS's export, --estimator ins), got {args.out!r}")
    if args.out:  # the provenance .json beside --out must not be one of the inputs
        from pathlib import Path

        jp = Path(os.path.splitext(args.out)[0] + ".json").resolve()
        for flag, v in (("LOG.h5", args.log), ("--init", args.init)):
            if v and Path(v).resolve() == jp:
                raise CLIError(f"--out: its provenance file {str(jp)!r} would overwrite the input {flag}; "
                               "choose another --out name")
    log, window = read_windowed(args)
    use_att = {"auto": log.attitude is not None, "on": True, "off": False}[args.attitude]
    if use_att and log.attitude is None:
        raise CLIError("--attitude on: the log has no /imu/attitude")
    contact = args.contact or ("none" if args.out else "normal")
    # the YAML target: tune the filter robot_localization's node runs (docs/ekf.md); --ekf can override
    config = ekf_config(args.ekf, contact=contact, use_attitude=use_att, **({"node": True} if args.out else {}))
    spec = Spec(tuple(s.strip() for s in args.tune.split(",") if s.strip()), args.q_form, args.r_form)
    base = default_params(dtype)
    if args.init:
        try:
            with open(args.init) as f:
                noise = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise CLIError(f"--init: cannot read {args.init} as JSON ({e})") from None
        base = params_from_noise(noise, base)
    data = data_from_log(log, events=args.events, dtype=dtype, bias=bool(getattr(config, "bias", False)),
                         ground=bool(getattr(config, "ground", False)))
    has_truth = log.truth is not None and log.truth.velocity is not None
    ref = log.reference if not has_truth else None
    if args.loss == "auto":   # docs/tuning.md: calibrated mse is the most accurate where truth exists
        args.loss = auto_loss(data) if has_truth else "nll"   # a reference is not truth: mse only when asked
    if args.loss in ("truth-nll", "nees") and not has_truth:
        raise CLIError(f"--loss {args.loss}: needs /truth (a reference trajectory is not truth: use --loss mse "
                       "against it, or nll)")
    if args.loss == "mse" and not has_truth and (ref is None or (ref.velocity is None and ref.velocity_body is None)):
        raise CLIError("--loss mse: needs /truth/velocity or a /reference velocity (import the flight with a "
                       "reference stream: docs/real-logs.md); use --loss nll for logs without either")
    args.segment = min(args.segment, max(1, int(log.n_steps)))  # a segment beyond the log is the whole log
    if args.segment:
        data = pad_time(data, args.segment)   # zero-information samples (as tune does): one compiled shape
    polish = args.polish if args.optimizer == "adam" else 0
    with progress(2 * (args.steps + polish), "tune (first step compiles)", args, unit="step") as bar:
        last: dict = {}

        def cb(rec):   # the bar's postfix, and the plain line's tail when stderr is not a terminal
            if "eval_validation" in rec:
                last.update(train=f"{rec['eval_train']:.5g}", validation=f"{rec['eval_validation']:.5g}")
            bar.set(bar.n + 1, desc="tune", loss=f"{rec['loss']:.5g}", **last)

        try:
            from cio_jax.tuning.ident import tune_identified

            res, ident = tune_identified(config, data, loss=args.loss, spec=spec, base=base, steps=args.steps,
                                         batch=args.batch, lr=args.lr, optimizer=args.optimizer,
                                         validation=args.validation, seed=args.seed, eval_every=args.eval_every,
                                         patience=args.patience, segment=args.segment, callback=cb, polish=polish,
                                         hold_auto=not args.no_hold)
        except NonFiniteLoss as e:
            raise CLIError(str(e)) from None
    held = data.take(res.validation_idx) if len(res.validation_idx) else data.take(res.train_idx)
    m_tuned = evaluate_params(config, res.params, held, P0=res.P0, truth_idx=res.truth_idx)
    m_def = evaluate_params(config, base, held, truth_idx=res.truth_idx)
    if not has_truth:   # NEES against a reference (an estimate, or mocap) is not a consistency check
        for m_ in (m_tuned, m_def):
            for k in ("anees", "anees_dof", "anees_bounds", "truth_nll"):
                m_.pop(k, None)
    h = res.history
    i = h["eval_step"].index(res.best_step)
    out = {
        "log": str(args.log), "loss": args.loss,
        "loss_against": ("truth" if has_truth else f"reference: {ref.describe()}" if args.loss == "mse" and ref
                         else "no truth (innovations)"), "tuned": list(spec.tune), "optimizer": args.optimizer, "polish": polish,
        "loss_train": h["eval_train"][i], "loss_validation": h["eval_validation"][i],
        "loss_train_initial": h["eval_train"][0], "loss_validation_initial": h["eval_validation"][0],
        "best_step": res.best_step, "steps_run": res.n_steps_run, "stopped_early": res.stopped_early,
        "covariance_scale": res.covariance_scale,
        "n_train": int(len(res.train_idx)), "n_validation": int(len(res.validation_idx)),
        "metrics_on": "validation" if len(res.validation_idx) else "training",
        "nll_validation_tuned": m_tuned["nll"], "nll_validation_default": m_def["nll"],
        "nis_per_dof_validation_tuned": m_tuned["nis_per_dof"], "nis_per_dof_validation_default": m_def["nis_per_dof"],
        "vel_rmse_validation_tuned": m_tuned.get("vel_rmse"), "vel_rmse_validation_default": m_def.get("vel_rmse"),
        "anees_validation": m_tuned.get("anees"), "anees_validation_default": m_def.get("anees"),
        "anees_dof": m_tuned.get("anees_dof"), "anees_bounds": m_tuned.get("anees_bounds"),
        "n_bad_steps_validation": m_tuned["n_bad_steps"],
        "wall_s": res.wall_s, "filter_episode_evals": res.n_filter_evals, "window": window,
        **ident_summary(ident),
        "Q_diag": np.diag(np.asarray(res.params.Q)).tolist(),
        "R_gyro_diag": np.diag(np.asarray(res.params.R_gyro)).tolist(),
        "R_accel_diag": np.diag(np.asarray(res.params.R_accel)).tolist(),
    }
    files = []
    if args.plot:
        files += plot_history(res, args.plot)
    if args.out:
        from cio_jax.files import file_sha256

        prov = provenance(res, data=None, source=os.path.abspath(args.log), data_sha256=file_sha256(args.log),
                          metrics={"tuned": m_tuned, "default": m_def, "on": out["metrics_on"]})
        prov["data"].update(n_episodes=data.n_episodes, n_steps=int(log.n_steps), episodes_option=None if args.episodes is None else args.episodes.text,
                            events=args.events, arrays_sha256=data_hash(data))
        jpath = os.path.splitext(args.out)[0] + ".json"
        P0 = res.P0 if res.P0 is not None else np.asarray(data.P0[0])
        header = (f"cio tune {os.path.basename(args.log)}: loss {args.loss}, tuned {','.join(spec.tune)}, "
                  f"validation {out['loss_validation']}\nprovenance: {os.path.basename(jpath)} "
                  f"(data sha256 {prov['data']['sha256'][:16]}...)")
        rate = 1.0 / float(np.median(np.diff(np.asarray(log.time)[0]))) if log.n_steps > 1 else 100.0
        from cio_jax.jsonio import to_json
        from cio_jax.cli._options import write_text_atomic
        from cio_jax.ekf import ros_export
        import sys

        has_q = log.attitude is not None and bool(np.isfinite(np.asarray(log.valid_data("attitude"))).any())
        ex = ros_export(res.params, P0, config=config, layout=args.layout, use_attitude=use_att,
                        frequency=round(rate, 3), header=header, orientation_in_messages=has_q)
        for w in ex.warnings:
            print(f"cio tune: warning: {w}", file=sys.stderr)
        prov["identifiability"] = {"status": out["status"], "held": out["held"], **out["identifiability"],
                                   "rule": out["identifiability_rule"]}
        prov["export"] = {"yaml": os.path.basename(args.out), "layout": args.layout, "target": ex.settings["target"],
                          "ros": "ROS 2" if args.layout == "ros2" else "ROS 1", "node_parameters": ex.settings,
                          "initial_estimate_covariance": np.asarray(P0, float).tolist(),
                          "orientation_in_messages": has_q, "warnings": list(ex.warnings)}
        write_text_atomic(args.out, ex.text, "--out")
        write_text_atomic(jpath, to_json(prov, indent=2),
                          "--out (its provenance .json)")
        files += [args.out, jpath]
    out["files"] = files
    if args.json:
        print_json(out)
        return 0
    from cio_jax.cli._options import fmt_metric

    f4 = lambda v: fmt_metric(v, ".4g", "undefined").replace(" (undefined)", "")  # noqa: E731
    print(f"{args.log}: tuned {','.join(spec.tune)} by {args.optimizer} on loss {args.loss}: "
          f"{out['n_train']} training / {out['n_validation']} validation "
          f"{'episodes' if window is None else 'windows of %.3g s' % window['window_s']}, "
          f"{res.n_steps_run} steps{' (early stop)' if res.stopped_early else ''}, best at step {res.best_step}, "
          f"{res.wall_s:.1f} s")
    if out["loss_against"].startswith("reference"):
        print(f"  mse vs {out['loss_against']} (not ground truth)")
    print_identifiability(ident)
    print(f"  loss: training {f4(out['loss_train_initial'])} -> {f4(out['loss_train'])}, "
          f"validation {f4(out['loss_validation_initial'])} -> {f4(out['loss_validation'])}")
    print(f"  on the {out['metrics_on']} episodes          default     tuned")
    for label, a, b in (("innovation NLL / measurement", m_def["nll"], m_tuned["nll"]),
                        ("NIS per dof (1 = consistent)", m_def["nis_per_dof"], m_tuned["nis_per_dof"]),
                        ("velocity RMSE" + (" vs reference" if ref is not None else "") + " [m/s]",
                         m_def.get("vel_rmse"), m_tuned.get("vel_rmse")),
                        ("ANEES", m_def.get("anees"), m_tuned.get("anees"))):
        if label == "ANEES" and not has_truth:
            continue   # no NEES against a reference (it is not ground truth)
        print(f"  {label:34s}{f4(a):>10s}{f4(b):>10s}")
    if out["anees_bounds"]:
        lo, hi = out["anees_bounds"]
        print(f"  ANEES over {out['anees_dof']} states; 95 % bounds for the average of {len(held.x0)} episodes: "
              f"[{lo:.3g}, {hi:.3g}]")
    for p in files:
        print("wrote", p)
    return 0


__all__ = ["register", "ekf_config", "read_windowed"]
