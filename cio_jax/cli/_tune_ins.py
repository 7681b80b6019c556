"""``cio tune --estimator ins``: tune the strapdown INS's noise (docs/tuning.md,
"Tuning the INS"), with the identifiability rule at the solution (``cio_jax.tuning.ident``),
and export it as our JSON (format ``cio_jax.tuned-ins/1``) for ``cio evaluate
--estimator ins --params``."""

from __future__ import annotations

import os

from cio_jax.errors import CLIError


def run_ins(args) -> int:
    from cio_jax.cli._common import print_json
    from cio_jax.cli._options import apply_precision, progress

    if args.ekf:
        raise CLIError("--ekf: applies to --estimator ekf only (the INS's options are --aid, --aid-rate, --ground, "
                       "--wheel); drop it")
    if args.polish:
        raise CLIError("--polish: applies to --estimator ekf only; use --optimizer lbfgs for the INS")
    if args.out and not args.out.endswith(".json"):
        raise CLIError(f"--out: expected a .json path with --estimator ins (the INS's parameters with their "
                       f"provenance, docs/tuning.md), got {args.out!r}")
    if args.out:
        from pathlib import Path

        if Path(args.out).resolve() == Path(args.log).resolve():
            raise CLIError("--out: would overwrite the input LOG.h5; choose another --out name")
    dtype = apply_precision(args)
    from cio_jax.cli.tune import read_windowed
    from cio_jax.errors import CioError
    from cio_jax.tuning import NonFiniteLoss, Spec, data_hash, evaluate_params, pad_time, plot_history, provenance
    from cio_jax.tuning.ident import tune_identified
    from cio_jax.tuning.ins import INS_DEFAULT_TUNE, INS_FORMAT, ins_data_from_log, ins_value

    log, window = read_windowed(args)
    if args.aid not in (None, "auto", "none") and log.attitude is None:
        raise CLIError(f"--aid {args.aid}: the log has no /imu/attitude")
    if args.wheel and log.encoder_counts is None:
        raise CLIError("--wheel: the log has no /encoder/counts")
    try:
        data, setup = ins_data_from_log(log, events=args.events, aid=args.aid or "auto", aid_rate_hz=args.aid_rate,
                                        ground=(args.ground or "on") == "on", wheel=bool(args.wheel), dtype=dtype)
    except CioError as e:
        raise CLIError(str(e)) from None
    config = setup.config
    names = tuple(s.strip() for s in (args.tune or ",".join(INS_DEFAULT_TUNE)).split(",") if s.strip())
    if args.tune is None:   # the default list without the σ of updates this filter does not make
        drop = {"normal_std"} if setup.events == "none" else set()
        drop |= {"ground_lateral_std", "ground_vertical_std"} if not config.ground else set()
        drop |= {"aid_tilt_std"} if config.aid == "none" else set()
        names = tuple(n for n in names if n not in drop)
    spec = Spec(names)
    has_truth = log.truth is not None and log.truth.velocity is not None and log.truth.quat is not None
    ref = log.reference if not has_truth else None
    has_ref = ref is not None and (ref.velocity is not None or ref.velocity_body is not None)
    if args.loss == "auto":   # docs/tuning.md, "Tuning the INS": not mse (it cannot see the noise's scale)
        args.loss = "truth-nll" if has_truth else "nll"
    if args.loss in ("truth-nll", "nees") and not has_truth:
        raise CLIError(f"--loss {args.loss}: needs /truth (a reference trajectory is not truth: use --loss mse "
                       "against it, or nll)")
    if args.loss == "mse" and not (has_truth or has_ref):
        raise CLIError("--loss mse: needs /truth/velocity or a /reference velocity; use --loss nll for logs "
                       "without either")
    args.segment = min(args.segment, max(1, int(log.n_steps)))
    data = pad_time(data, args.segment)
    with progress(2 * args.steps, "tune INS (first step compiles)", args, unit="step") as bar:
        last: dict = {}

        def cb(rec):
            if "eval_validation" in rec:
                last.update(train=f"{rec['eval_train']:.5g}", validation=f"{rec['eval_validation']:.5g}")
            bar.set(bar.n + 1, desc="tune INS", loss=f"{rec['loss']:.5g}", **last)

        try:
            res, ident = tune_identified(config, data, spec=spec, loss=args.loss, hold_auto=not args.no_hold,
                                         steps=args.steps, batch=args.batch, lr=args.lr, optimizer=args.optimizer,
                                         validation=args.validation, seed=args.seed, eval_every=args.eval_every,
                                         patience=args.patience, segment=args.segment, callback=cb,
                                         calibrate_scale=False)
        except NonFiniteLoss as e:
            raise CLIError(str(e)) from None
    from cio_jax.ekf import default_ins_params

    base = default_ins_params(dtype)
    held = data.take(res.validation_idx) if len(res.validation_idx) else data.take(res.train_idx)
    m_tuned = evaluate_params(config, res.params, held, truth_idx=res.truth_idx)
    m_def = evaluate_params(config, base, held, truth_idx=res.truth_idx)
    m_all = evaluate_params(config, res.params, data, truth_idx=res.truth_idx)   # what cio evaluate sees
    m_fit = evaluate_params(config, res.params, data.take(res.train_idx), truth_idx=res.truth_idx)
    loss_exported = _loss_of(args.loss, m_fit)
    for n, hd in ident["held"].items():   # with a calibrated scale, the held values carry it too
        hd["exported_value"] = float(ins_value(res.params, n))
    if not has_truth:
        for m_ in (m_tuned, m_def, m_all):
            for k in ("anees", "anees_dof", "anees_bounds", "anees_inside", "truth_nll"):
                m_.pop(k, None)
    h = res.history
    i = h["eval_step"].index(res.best_step)
    values = {n: float(ins_value(res.params, n)) for n in spec.tune}
    defaults = {n: float(ins_value(base, n)) for n in spec.tune}
    out = {
        "log": str(args.log), "estimator": "ins", "loss": args.loss,
        "loss_against": ("truth (world-frame velocity)" if has_truth else f"reference: {ref.describe()}"
                         if args.loss == "mse" and has_ref else "no truth (innovations)"),
        "tuned": list(spec.tune), "optimizer": args.optimizer,
        **ident_summary(ident),
        "values": values, "defaults": defaults,
        "config": {**config._asdict(), "aid_rate_hz": setup.aid_rate_hz if config.aid != "none" else None},
        "events": setup.events, "events_reason": setup.events_reason,
        "loss_train": h["eval_train"][i], "loss_validation": h["eval_validation"][i],
        "loss_exported": loss_exported,
        "loss_train_initial": h["eval_train"][0], "loss_validation_initial": h["eval_validation"][0],
        "best_step": res.best_step, "steps_run": res.n_steps_run, "stopped_early": res.stopped_early,
        "covariance_scale": res.covariance_scale,
        "n_train": int(len(res.train_idx)), "n_validation": int(len(res.validation_idx)),
        "metrics_on": "validation" if len(res.validation_idx) else "training",
        "nll_validation_tuned": m_tuned["nll"], "nll_validation_default": m_def["nll"],
        "nis_per_dof_validation_tuned": m_tuned["nis_per_dof"], "nis_per_dof_validation_default": m_def["nis_per_dof"],
        "vel_rmse_validation_tuned": m_tuned.get("vel_rmse"), "vel_rmse_validation_default": m_def.get("vel_rmse"),
        "anees_validation": m_tuned.get("anees"), "anees_validation_default": m_def.get("anees"),
        "vel_world_rmse_all_tuned": m_all.get("vel_rmse"),
        "n_bad_steps_validation": m_tuned["n_bad_steps"],
        "wall_s": res.wall_s, "filter_episode_evals": res.n_filter_evals, "window": window,
    }
    files = []
    if args.plot:
        files += plot_history(res, args.plot)
    if args.out:
        from cio_jax.cli._options import write_text_atomic
        from cio_jax.files import file_sha256
        from cio_jax.jsonio import to_json

        prov = provenance(res, data=None, source=os.path.abspath(args.log), data_sha256=file_sha256(args.log),
                          metrics={"tuned": m_tuned, "default": m_def, "on": out["metrics_on"], "all": m_all},
                          format=INS_FORMAT)
        prov["config"] = out["config"]
        prov["data"].update(n_episodes=data.n_episodes, n_steps=int(log.n_steps),
                            episodes_option=None if args.episodes is None else args.episodes.text,
                            events=args.events, events_used=setup.events, window=window,
                            arrays_sha256=data_hash(data))
        prov["identifiability"] = {"status": ident["status"], "held": ident["held"],
                                   **out["identifiability"], "rule": ident["rule"]}
        prov["values"], prov["defaults"] = values, defaults
        prov["loss_exported"] = loss_exported   # the tune loss of these parameters on the training episodes
        prov["export"] = {"json": os.path.basename(args.out), "estimator": "ins",
                          "use": "cio evaluate LOG.h5 --estimator ins --params " + os.path.basename(args.out)}
        write_text_atomic(args.out, to_json(prov, indent=2), "--out")
        files.append(args.out)
    out["files"] = files
    if args.json:
        print_json(out)
        return 0
    from cio_jax.cli._options import fmt_metric

    f4 = lambda v: fmt_metric(v, ".4g", "undefined").replace(" (undefined)", "")  # noqa: E731
    print(f"{args.log}: tuned the INS's {','.join(spec.tune)} by {args.optimizer} on loss {args.loss}: "
          f"{out['n_train']} training / {out['n_validation']} validation "
          f"{'episodes' if window is None else 'windows of %.3g s' % window['window_s']}, "
          f"{res.n_steps_run} steps{' (early stop)' if res.stopped_early else ''}, best at step {res.best_step}, "
          f"{res.wall_s:.1f} s; events from {setup.events}")
    print_identifiability(ident)
    print(f"  loss: training {f4(out['loss_train_initial'])} -> {f4(out['loss_train'])}, "
          f"validation {f4(out['loss_validation_initial'])} -> {f4(out['loss_validation'])}")
    print(f"  {'parameter':24s}{'default':>12s}{'tuned':>12s}")
    for n in spec.tune:
        print(f"  {n:24s}{defaults[n]:12.4g}{values[n]:12.4g}")
    print(f"  on the {out['metrics_on']} episodes          default     tuned")
    for label, a, b in (("innovation NLL / measurement", m_def["nll"], m_tuned["nll"]),
                        ("NIS per dof (1 = consistent)", m_def["nis_per_dof"], m_tuned["nis_per_dof"]),
                        ("world velocity RMSE" + (" vs reference" if ref is not None else "") + " [m/s]",
                         m_def.get("vel_rmse"), m_tuned.get("vel_rmse")),
                        ("ANEES (velocity, 3 dof)", m_def.get("anees"), m_tuned.get("anees"))):
        if label.startswith("ANEES") and not has_truth:
            continue
        print(f"  {label:34s}{f4(a):>10s}{f4(b):>10s}")
    for p in files:
        print("wrote", p)
    return 0


def _loss_of(loss: str, m: dict):
    """The tuning loss from ``metrics_from_terms``' numbers (the exported parameters' loss)."""
    import math

    if loss == "nll":
        return m.get("nll")
    if loss == "mse":
        return m.get("mse")
    if loss == "truth-nll":
        return m.get("truth_nll")
    if loss == "nis":
        v = m.get("nis_per_dof")
        return abs(math.log(v)) if v and v > 0 else None
    if loss == "nees":
        v, n = m.get("anees"), m.get("anees_dof")
        return abs(math.log(v / n)) if v and n else None
    return None


def ident_summary(ident: dict) -> dict:
    """The identifiability keys of ``cio tune --json`` (and the export)."""
    return {"status": ident["status"], "held": ident["held"],
            "identifiability": {k: ident["analysis"][k] for k in ("names", "correlation", "condition_number",
                                                                    "no_information", "collinear",
                                                                    "information_diagonal", "positive_definite")},
            "identifiability_rule": ident["rule"]}


def print_identifiability(ident: dict) -> None:
    """The status word, the held parameters and the information's condition number (text output)."""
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
