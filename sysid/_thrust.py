"""Thrust and drag-torque identification from free-flight segments.

Physics (the paper's multibody model, eq. (3a)-(5b); all in the body frame, no contact
in free flight):

- force:  m_t (a - b_e) = f_in with f_in = C_T sum_i n_i^2 a_i (thrust axes a_i) and
  b_e episode e's accelerometer bias (fitted by default: an unmodelled bias otherwise
  biases C_T, and its uncertainty belongs in C_T's); the residual r_f = m_t (a - b_e) -
  f_in is what the force observer (5a) integrates: the fit makes it read zero;
- moment, momentum form (the moment observer 5b with M_e = 0): over a window
  [t_s, t_e] of w samples, r_m = H(t_e) - H(t_s) + int (gamma x H) dt - int M_in dt = 0,
  M_in = C_T sum (p_i - c) x a_i n_i^2 - C_Q sum s_i a_i n_i^2 (c: an optional CoM
  offset), integrals by Simpson/trapezoid; windows entirely in free flight only.

Inputs are rotor speeds (fit C_T, C_Q) or PWM commands (fit the per-rotor PWM -> thrust
quadratic and C_Q; with PWM the z bias is absorbed by the quadratic's constant term and
only the x, y bias is fitted).  Options: a first-order motor lag, ``force_only`` (the
force balance alone; C_Q held), ``com_offset``.

Modules, in the order a fit runs them:

- ``_types``: errors, ``FitOptions``, ``FitData``, ``Prepared``, ``ThrustFit``;
- ``_prepare``: free-flight masks, moment windows, the loss arrays;
- ``_model``: the parameter layout, residuals, loss, fitted vehicle, closed form;
- ``_optimize``: compiled optax L-BFGS chunks, reweighting / outlier rounds;
- ``_stats``: Hessian and Newey-West (HAC) standard errors, C_Q identifiability and
  force-vs-moment balance diagnostics;
- ``_stage``: one least-squares stage from those (force, moment or joint);
- ``_assess``: the identifiability report, plausibility, hover figure, status word.

``fit_thrust`` composes the stages.  It always reports: a C_Q that comes out non-positive or
unidentifiable is a warning (the written vehicle keeps its C_Q), never an abort.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from cio_jax.io import FlightLog
from cio_jax.model import VehicleConfig
from cio_jax.sysid._assess import assess
from cio_jax.sysid._ident import bias_axes_to_fix
from cio_jax.sysid._model import fitted_vehicle
from cio_jax.sysid._prepare import resolve_vehicle
from cio_jax.sysid._stage import fit_stage
from cio_jax.sysid._stats import balance_warning
from cio_jax.sysid._types import FitOptions, ThrustFit


def fit_thrust(log: FlightLog, cfg: VehicleConfig | None = None, opts: FitOptions = FitOptions(),
               progress: Callable[[int, int, int, float], None] | None = None) -> ThrustFit:
    """Fit thrust/torque coefficients from the free-flight part of ``log``.

    Default (``opts.ct_from="auto"``): the **force stage** fits C_T (or the PWM map)
    and the accelerometer bias from the force rows alone; the identifiability rule
    (``_ident``) may hold bias axes at 0 and repeat it; the **moment stage** then
    fits C_Q (and the CoM offset) from the moment windows with C_T held, so a moment
    model that does not fit never pulls C_T; when the two balances agree, the joint
    fit follows, warm-started.  ``ct_from="joint"`` fits everything together (the
    moment rows then inform C_T through the arms).  The result carries the
    identifiability report, the plausibility checks, the hover consistency figure
    and a status word.

    Args:
        log: the flight log (free flight, IMU and rotor data).
        cfg: the vehicle config; default the one stored in the log.
        opts: the fit's options.
        progress: ``progress(rounds_done, n_rounds, iterations, loss)``, called
            between compiled chunks (the CLI drives a progress bar with it).

    Returns:
        The ``ThrustFit``.

    Raises:
        SysidError: the log cannot support the fit (no vehicle, no free flight, ...).
        SchemaError: the log lacks a dataset the fit needs.
    """
    cfg = resolve_vehicle(log, cfg)
    staged = not opts.force_only and opts.ct_from != "joint" and (opts.fits_cq or opts.com_offset)
    n_stages = 3 if staged and opts.ct_from == "auto" else (2 if staged else 1)
    state = {"stage": 0, "iters": 0}

    def prog(r, n, it, loss):
        if progress is not None:
            progress(min(state["stage"] * n + r, n * n_stages), n * n_stages, state["iters"] + it, loss)

    def identified(s, fixed, theta0=None):
        """Fit; hold the bias axes the rule names at 0 and fit again (at most 3 repeats)."""
        first = None
        for _ in range(4):
            f = fit_stage(log, cfg, s, prog, theta0)
            found = f.identifiability["pairs"]
            first = found if first is None else first
            new = {a: p for a, p in bias_axes_to_fix(found).items() if a not in fixed}
            if not (opts.accel_bias and opts.bias_auto and new):
                break
            fixed.update(new)
            s = dataclasses.replace(s, bias_fixed=tuple(sorted(set(s.bias_fixed) | set(new))))
        state["iters"] += sum(f.iterations)
        state["stage"] += 1
        return f, s, first

    fixed: dict[int, dict] = {}
    s1 = dataclasses.replace(opts, force_only=True, com_offset=False) if staged else opts
    fit1, s1, first_pairs = identified(s1, fixed)
    fit = fit1
    if not staged:
        fit.diagnostics["ct_from"] = ("force rows" if opts.force_only else "force and moment rows (joint fit)")
    else:
        core = {k: v for k, v in fit1.values.items() if k in ("C_T", "pwm_a", "pwm_b", "pwm_c", "tau")}
        cfg2 = fitted_vehicle(cfg, core)
        log2 = log
        if fit1.accel_bias:
            b = np.zeros((log.n_episodes, 3))
            for e in fit1.accel_bias:
                for ax, v in zip(e["axes"], e["value_m_s2"]):
                    b[e["episode"], "xyz".index(ax)] = v
            log2 = log.replace(accel=np.asarray(log.accel) - b[:, None, :])
        s2 = dataclasses.replace(opts, hold_core=True, accel_bias=False, force_only=False, bias_fixed=())
        fit2 = fit_stage(log2, cfg2, s2, prog)
        state["iters"] += sum(fit2.iterations)
        state["stage"] += 1
        bal = fit2.diagnostics.get("balance", {})
        disagree = balance_warning(bal, cfg.arm_length, com_given=opts.com_offset) if bal else "no moment windows"
        if opts.ct_from == "auto" and not disagree:
            sj = dataclasses.replace(opts, ct_from="joint", bias_fixed=s1.bias_fixed)
            # warm start: the force stage's thrust and bias, the moment stage's C_Q / CoM
            # (the same optimum, in fewer L-BFGS iterations)
            th0 = {**dict(zip(fit1.identifiability["names"], np.asarray(fit1.identifiability["theta"], float))),
                   **dict(zip(fit2.identifiability["names"], np.asarray(fit2.identifiability["theta"], float)))}
            fit, _, _ = identified(sj, fixed, th0)
            fit.diagnostics["ct_from"] = (f"force and moment rows (joint fit): the roll/pitch moment balance agrees "
                                          f"with the force balance (thrust scale {bal.get('k_moment', float('nan')):.4f}"
                                          f" +- {bal.get('k_moment_se', float('nan')):.4f} vs "
                                          f"{bal.get('k_force', float('nan')):.4f})")
        else:
            fit = _merge(fit1, fit2, cfg)
            why = ("--ct-from force" if opts.ct_from == "force" else
                   f"the roll/pitch moment balance disagrees with the force balance (thrust scale "
                   f"{bal.get('k_moment', float('nan')):.4f} +- {bal.get('k_moment_se', float('nan')):.4f} vs "
                   f"{bal.get('k_force', float('nan')):.4f} +- {bal.get('k_force_se', float('nan')):.4f})")
            fit.diagnostics["ct_from"] = (f"force rows ({why}); C_Q from the moment windows with the thrust model held")
    assess(fit, log, cfg, opts, fixed, first_pairs or [])
    return fit


def _merge(f1: ThrustFit, f2: ThrustFit, cfg: VehicleConfig) -> ThrustFit:
    """The force stage's C_T (or PWM map), bias and force residuals with the moment stage's
    C_Q, CoM offset, moment residuals and balance diagnostics (separate stages: their
    correlation is 0 by construction)."""
    keep = [i for i, n in enumerate(f2.names) if n not in f1.names]      # the force stage's tau stays
    names = f1.names + tuple(f2.names[i] for i in keep)
    P1, P = len(f1.names), len(f1.names) + len(keep)
    corr = np.zeros((P, P))
    corr[:P1, :P1] = f1.corr
    corr[P1:, P1:] = np.asarray(f2.corr)[np.ix_(keep, keep)]
    k2 = set(f2.values) - set(f1.values)
    values = {**f1.values, **{k: v for k, v in f2.values.items() if k in k2}}
    stderr = {**f1.stderr, **{k: v for k, v in f2.stderr.items() if k in k2}}
    robust = {**f1.stderr_robust, **{k: v for k, v in f2.stderr_robust.items() if k in k2}}
    res = dict(f1.residuals)
    for k in ("moment_window_rms_Nms", "moment_rms_Nm", "window_s"):
        res[k] = f2.residuals[k]
    samples = dict(f1.samples)
    samples["used moment windows"] = f2.samples["used moment windows"]
    cf = None
    if f1.closed_form is not None and f2.closed_form is not None:
        cf = {"values": {**f1.closed_form["values"], **f2.closed_form["values"]},
              "max_rel_diff": max(f1.closed_form["max_rel_diff"], f2.closed_form["max_rel_diff"]),
              "max_diff_in_stderr": max(f1.closed_form["max_diff_in_stderr"], f2.closed_form["max_diff_in_stderr"])}
    elif f1.closed_form is not None and not f2.names:
        cf = f1.closed_form
    warnings = list(f1.warnings) + [w for w in f2.warnings if w not in f1.warnings]
    written = {**f1.written, **{k: v for k, v in f2.written.items() if k in k2}}
    diag = dict(f1.diagnostics)
    diag["balance"] = f2.diagnostics.get("balance", {})
    diag["force_only"] = False
    diag["com_offset_fitted"] = f2.diagnostics.get("com_offset_fitted", False)
    diag["moment_stage"] = {"hac_lags": f2.diagnostics.get("hac_lags"),
                            "note": "C_Q (and the CoM offset) from the moment windows with C_T held at the force "
                                    "stage's value; C_T's uncertainty is not propagated into C_Q's"}
    timing = {k: f1.timing.get(k, 0.0) + f2.timing.get(k, 0.0) for k in f1.timing}
    ident = dict(f1.identifiability)
    ident["moment_stage"] = {"names": f2.identifiability["names"], "corr": f2.identifiability["corr"],
                             "condition_number": f2.identifiability["condition_number"],
                             "pairs": f2.identifiability["pairs"]}
    return ThrustFit(f1.inputs, names, values, stderr, corr, res, samples, cf, f1.iterations + f2.iterations,
                     f1.optimiser_converged and f2.optimiser_converged, f1.loss_history + f2.loss_history,
                     fitted_vehicle(cfg, written), stderr_robust=robust, timing=timing, warnings=warnings,
                     accel_bias=f1.accel_bias, diagnostics=diag, written=written, identifiability=ident,
                     r_f=f1.r_f, r_m=f2.r_m, mask_f=f1.mask_f, mask_m=f2.mask_m, time=f1.time)
