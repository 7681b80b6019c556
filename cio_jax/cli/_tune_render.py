"""``cio tune``'s text report (both estimators)."""

from __future__ import annotations

from cio_jax.cli._options import fmt_metric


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
