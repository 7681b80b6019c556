"""Thrust and drag-torque identification from free-flight segments (issues 7, 15, 10).

Physics (SPEC section 3; all in the body frame, no contact in free flight):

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
  force-vs-moment balance diagnostics.

``fit_thrust`` composes them.  It always reports: a C_Q that comes out non-positive or
unidentifiable is a warning (the written vehicle keeps its C_Q), never an abort.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

from cio_jax.io import FlightLog
from cio_jax.model import PwmMap, VehicleConfig
from cio_jax.sysid._model import (  # noqa: F401  (re-exported: tests and callers use them)
    _physical,
    _scales,
    _theta,
    bias_axes,
    closed_form,
    fitted_vehicle,
    layout,
    param_names,
    pwm_coeffs_from_normalised,
    residuals,
)
from cio_jax.sysid._ident import (
    RHO_COLLINEAR,
    bias_axes_to_fix,
    hover_check_pwm,
    hover_check_speed,
    hover_samples,
    information,
    is_bias,
    pairs,
    plausibility,
)
from cio_jax.sysid._optimize import Fitter, OptState, make_fitter, run_rounds  # noqa: F401
from cio_jax.sysid._prepare import free_flight_mask, prepare  # noqa: F401
from cio_jax.sysid._stats import (
    SIGMA_FLOOR_F,
    SIGMA_FLOOR_M,
    _rms_sigma,
    balance_check,
    balance_warning,
    cq_warning,
    hac_covariance,
    hac_lags,
    hessian_covariance,
)
from cio_jax.sysid._types import (  # noqa: F401
    PWM_CENTER,
    PWM_HALF,
    FitData,
    FitOptions,
    Prepared,
    SysidError,
    ThrustFit,
)


def _initial_u(cfg: VehicleConfig, inputs: str, opts: FitOptions, n_episodes: int, scale: jnp.ndarray) -> jnp.ndarray:
    lay = layout(inputs, opts, n_episodes)
    n_names = lay["n"].stop
    u = jnp.ones(n_names)
    if inputs == "pwm" and not opts.hold_core:  # start from the vehicle's PWM map (in normalised form)
        pc = cfg.pwm
        x0 = np.array([-1.0, 0.0, 1.0])
        pw = PWM_CENTER + PWM_HALF * x0
        t0 = pc.a * pw**2 + pc.b * pw + pc.c
        abc = np.linalg.solve(np.stack([x0**2, x0, np.ones(3)], -1), t0)
        u = u.at[:3].set(jnp.asarray(abc) / scale[:3])
    if "tau" in lay:
        u = u.at[lay["tau"].start].set(1.0)  # tau = tau_ref
    if "com" in lay:
        u = u.at[lay["com"]].set(0.0)
    if "bias" in lay:
        u = u.at[lay["bias"]].set(0.0)
    return u


def _warm_u(u0: jnp.ndarray, names: tuple, scale: jnp.ndarray, opts: FitOptions, theta0: dict) -> jnp.ndarray:
    """``u0`` with the parameters named in ``theta0`` (physical values, as in
    ``identifiability["theta"]``) set from it: the joint fit starts where the force and
    moment stages ended instead of at the vehicle's values."""
    sc = np.asarray(scale)
    u = np.asarray(u0, dtype=np.float64).copy()
    for i, name in enumerate(names):
        v = theta0.get(name)
        if v is None or not np.isfinite(v):
            continue
        if name == "tau" and opts.motor_lag:
            if v > 0:
                u[i] = 1.0 + np.log(v / sc[i])
        else:
            u[i] = v / sc[i]
    return jnp.asarray(u, dtype=jnp.asarray(u0).dtype)


def _fit_stage(log: FlightLog, cfg: VehicleConfig | None, opts: FitOptions, progress=None,
               theta0: dict | None = None) -> ThrustFit:
    """One least-squares fit (the force stage, the moment stage, or the joint fit);
    ``theta0`` (name -> value) warm-starts the named parameters."""
    clock = time.perf_counter
    t_start = clock()
    prep = prepare(log, cfg, opts)
    t_prep = clock()
    cfg, inputs, p = prep.cfg, prep.inputs, prep.params
    E = log.n_episodes
    kopts = opts.compile_key()
    names = param_names(inputs, kopts, E)
    fitter = make_fitter(inputs, kopts)
    scale = jnp.asarray(_scales(cfg, inputs, kopts, E))
    u0 = _initial_u(cfg, inputs, kopts, E, scale)
    if theta0:
        u0 = _warm_u(u0, names, scale, kopts, theta0)
    u, data, r_f, r_m, iters, history, converged = run_rounds(prep, fitter, u0, scale, opts, progress)
    t_opt = clock()
    data_fit = data  # the weights of the final round (the closed-form check uses them)
    th = np.asarray(_theta(u, scale, kopts, inputs))
    # final residual scales: sum of squares / (N - p), per axis
    mf, mm = np.asarray(data.mask_f).astype(bool), np.asarray(data.mask_m).astype(bool)
    n_f, n_m = int(mf.sum()), 0 if opts.force_only else int(mm.sum())
    n_res = 3 * (n_f + n_m)
    dof = max(1e-9, 1.0 - len(names) / max(1, n_res))
    data = data._replace(sig_f=jnp.asarray(_rms_sigma(r_f, mf, dof, SIGMA_FLOOR_F)),
                         sig_m=jnp.asarray(_rms_sigma(r_m, mm, dof, SIGMA_FLOOR_M)))
    Hu, jac = (np.asarray(x) for x in fitter.hessian(u, data, p, scale))
    cov = hessian_covariance(Hu, jac)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    lags = opts.hac_lags if opts.hac_lags is not None else hac_lags(r_f, mf)
    cov_hac = hac_covariance(cov, fitter.jacobian(jnp.asarray(th), data, p), r_f, r_m, data, lags, opts.window,
                             opts.force_only)
    se_hac = np.sqrt(np.clip(np.diag(cov_hac), 0, None))
    lay = layout(inputs, kopts, E)
    info = information(_flown_basis(Hu, prep, lay) if inputs == "pwm" and not kopts.hold_core else Hu)
    core = slice(0, lay["bias"].start) if "bias" in lay else slice(0, len(names))
    cnames = names[core]
    csub = cov[core, core]
    cse = se[core]
    corr = csub / np.outer(cse, cse) if np.all(cse > 0) else np.full_like(csub, np.nan)
    values = _physical(th[core], cnames, inputs)
    stderr = dict(zip(cnames, (float(s) for s in cse)))
    stderr_robust = dict(zip(cnames, (float(s) for s in se_hac[core])))
    bias = None
    if "bias" in lay:
        ax = bias_axes(inputs, kopts)
        b, sb = th[lay["bias"]].reshape(E, len(ax)), se_hac[lay["bias"]].reshape(E, len(ax))
        bias = [{"episode": e, "axes": ["xyz"[a] for a in ax], "value_m_s2": b[e].tolist(),
                 "stderr_m_s2": sb[e].tolist()} for e in range(E)]
    if inputs == "pwm" and not opts.hold_core:  # propagate to (a, b, c): linear map of (alpha, beta, gamma)
        J = np.array([pwm_coeffs_from_normalised(*e) for e in np.eye(3)]).T
        for name, c in (("stderr", cov), ("robust", cov_hac)):
            cabc = J @ c[:3, :3] @ J.T
            for k, s in zip(("pwm_a", "pwm_b", "pwm_c"), np.sqrt(np.clip(np.diag(cabc), 0, None))):
                (stderr if name == "stderr" else stderr_robust)[k] = float(s)
    t_hess = clock()
    # diagnostics and warnings: the fit always reports
    warnings = []
    if not converged:
        warnings.append("the optimiser stopped before convergence (max_iter); the values may be off")
    w_cq = cq_warning(values, stderr, stderr_robust)
    if w_cq:
        warnings.append(w_cq)
    m_acc = cfg.total_mass * (np.asarray(data.accel) - (0.0 if "bias" not in lay else _bias_array(th, lay, inputs, E,
                                                                                                   kopts)))
    f_in = m_acc - r_f
    dt_med = float(np.median(np.asarray(data.dt)))
    bal = {}
    if not opts.force_only and mm.any():
        dH = np.asarray(data.dH)
        bal = balance_check(m_acc, f_in, mf, dH, dH - r_m, mm, opts.window * dt_med, cfg.weight)
        w_bal = balance_warning(bal, cfg.arm_length, com_given=opts.com_offset, staged=opts.hold_core)
        if w_bal:
            warnings.append(w_bal)
    written = {k: v for k, v in values.items() if not (k == "C_Q" and w_cq)}
    cf = None
    th_cf = closed_form(_PreparedView(prep, data_fit), kopts)
    if th_cf is not None and core.stop > core.start:
        rel = np.abs(th[core] - th_cf[core]) / np.maximum(np.abs(th_cf[core]), 1e-300)
        cf = {"values": dict(zip(cnames, (float(x) for x in th_cf[core]))),
              "max_rel_diff": float(rel.max()),
              "max_diff_in_stderr": float(np.max(np.abs(th[core] - th_cf[core]) / np.where(cse > 0, cse, np.inf)))}
    res = {
        "force_rms_N": [float(x) for x in np.sqrt(np.mean(r_f[mf] ** 2, axis=0))],
        "force_mean_N": [float(x) for x in np.mean(r_f[mf], axis=0)],
        "moment_window_rms_Nms": [float(x) for x in np.sqrt(np.mean(r_m[mm] ** 2, axis=0))] if n_m else None,
        "moment_rms_Nm": ([float(x) for x in np.sqrt(np.mean(r_m[mm] ** 2, axis=0)) / (opts.window * dt_med)]
                          if n_m else None),
        "window_s": opts.window * dt_med,
    }
    t_end = clock()
    timing = {"prepare_s": t_prep - t_start, "optimise_s": t_opt - t_prep, "hessian_s": t_hess - t_opt,
              "closed_form_and_report_s": t_end - t_hess, "total_s": t_end - t_start}
    samples = dict(prep.flags)
    samples["used force samples"] = n_f
    samples["used moment windows"] = n_m
    samples["excluded as contact outliers"] = int((prep.base_mask & ~mf).sum())
    diagnostics = {"hac_lags": int(lags), "balance": bal, "force_only": opts.force_only,
                   "accel_bias_fitted": opts.accel_bias, "com_offset_fitted": opts.com_offset,
                   "stderr_note": "stderr: Hessian (white residuals); stderr_robust: Newey-West HAC with hac_lags "
                                  "lags; both include the fitted accelerometer bias (a systematic term) when fitted"}
    ident = {"names": list(names), "corr": info["corr"], "condition_number": info["condition_number"],
             "theta": th, "pairs": pairs(names, info["corr"], th, opts.bias_bound), "cov_hac": cov_hac}
    return ThrustFit(inputs, cnames, values, stderr, corr, res, samples, cf, iters, converged, history,
                     fitted_vehicle(cfg, written), stderr_robust=stderr_robust, timing=timing, r_f=r_f, r_m=r_m,
                     mask_f=mf, mask_m=mm, time=prep.time, warnings=warnings, accel_bias=bias,
                     diagnostics=diagnostics, written=written, identifiability=ident)


def _flown_basis(Hu: np.ndarray, prep: Prepared, lay: dict) -> np.ndarray:
    """The information of the PWM map in the basis of the flown range, x' = (pwm - c) / h
    (c: median free-flight PWM, h: half its 1-99 % spread), where the quadratic's three
    terms are as separable as the data make them (in the fixed x = (pwm - 1500) / 500 a
    narrow range far from 1500, e.g. DShot 600..900, makes them collinear by the basis
    alone).  T = alpha x^2 + beta x + gamma = alpha' x'^2 + beta' x' + gamma' with
    (alpha', beta', gamma') = M (alpha, beta, gamma)."""
    pw = np.asarray(prep.data.inputs)[np.asarray(prep.data.mask_f).astype(bool)]
    if pw.size < 3:
        return Hu
    lo, hi = np.percentile(pw, [1, 99])
    c, h = float(np.median(pw)), max(0.5 * float(hi - lo), 1e-9)
    sc, d = h / PWM_HALF, (c - PWM_CENTER) / PWM_HALF
    M = np.array([[sc * sc, 0.0, 0.0], [2.0 * sc * d, sc, 0.0], [d * d, d, 1.0]])
    T = np.eye(Hu.shape[0])
    k = lay["core"]
    T[k, k] = M
    Ti = np.linalg.inv(T)
    return Ti.T @ Hu @ Ti


def _resolve_cfg(log: FlightLog, cfg: VehicleConfig | None) -> VehicleConfig:
    if cfg is not None:
        return cfg
    if not log.vehicle_toml:
        raise SysidError("/@vehicle_toml: the log has no vehicle config and none was given; thrust fitting "
                         "needs the mass, inertia and rotor layout (--vehicle FILE)")
    return log.vehicle()


def fit_thrust(log: FlightLog, cfg: VehicleConfig | None = None, opts: FitOptions = FitOptions(),
               progress: Callable[[int, int, int, float], None] | None = None) -> ThrustFit:
    """Fit thrust/torque coefficients from the free-flight part of ``log``.

    Default (``opts.joint`` False): the **force stage** fits C_T (or the PWM map) and the
    accelerometer bias from the force rows alone; the identifiability rule (``_ident``)
    may hold bias axes at 0 and repeat it; the **moment stage** then fits C_Q (and the
    CoM offset) from the moment windows with C_T held, so a moment model that does not
    fit never pulls C_T.  ``joint=True`` fits everything together (the moment rows
    then inform C_T through the arms).  The result carries the identifiability report,
    the plausibility checks, the hover consistency figure and a status word.

    ``progress(rounds_done, n_rounds, iterations, loss)`` is called between compiled
    chunks (the CLI drives a tqdm bar with it).
    """
    cfg = _resolve_cfg(log, cfg)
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
            f = _fit_stage(log, cfg, s, prog, theta0)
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
        fit2 = _fit_stage(log2, cfg2, s2, prog)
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
    _assess(fit, log, cfg, opts, fixed, first_pairs or [])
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


def _assess(fit: ThrustFit, log: FlightLog, cfg: VehicleConfig, opts: FitOptions, fixed: dict,
            first_pairs: list) -> None:
    """Identifiability report, plausibility checks, hover figure and the status word (in place)."""
    raw = fit.identifiability
    remaining = list(raw.get("pairs", [])) + list(raw.get("moment_stage", {}).get("pairs", []))
    ident = {
        "rule": (f"a pair is not separable when |rho| > {RHO_COLLINEAR}, or |rho| > 0.99 with an accelerometer bias "
                 f"beyond {opts.bias_bound:g} m/s^2 (rho from the inverse information matrix at the solution)"),
        "condition_number": raw.get("condition_number"),
        "names": raw.get("names"),
        "correlation": np.asarray(raw.get("corr")).tolist() if raw.get("corr") is not None else None,
        "max_abs_corr": _max_corr(raw.get("names", []), raw.get("corr")),
        "fixed": [{"parameter": f"bias_{'xyz'[a]}", "held_at_m_s2": 0.0, "pair": p["pair"], "rho": p["rho"],
                   "rule": p["rule"], "frees_it": "--fit-accel-bias"} for a, p in sorted(fixed.items())],
        "first_fit_pairs": first_pairs,
        "unidentified_pairs": remaining,
    }
    if "moment_stage" in raw:
        ms = raw["moment_stage"]
        ident["moment_stage"] = {"names": ms["names"], "condition_number": ms["condition_number"],
                                 "correlation": np.asarray(ms["corr"]).tolist()}
    fit.identifiability = ident
    fit.diagnostics["bias_fixed_axes"] = ["xyz"[a] for a in sorted(fixed)]
    for a, p in sorted(fixed.items()):
        fit.warnings.append(f"the accelerometer bias on {'xyz'[a]} is held at 0: the data cannot separate "
                            f"{p['pair'][0]} from {p['pair'][1]} (rho = {p['rho']:+.4f}; {p['rule']}); "
                            "--fit-accel-bias fits it anyway")
    # hover consistency (independent of the fit: raw accelerometer, logged rotor data)
    mf = fit.mask_f
    hm = hover_samples(np.asarray(log.accel), np.asarray(log.gyro), mf)
    if fit.inputs == "speed":
        hover = hover_check_speed(cfg, np.asarray(log.rotor_speed), hm, fit.values["C_T"])
    else:
        from cio_jax.model import pwm_to_thrust

        q = fit.vehicle.params()
        thr = np.asarray(pwm_to_thrust(q, jnp.asarray(log.rotor_pwm))).sum(-1)
        hover = hover_check_pwm(cfg, thr, hm)
    fit.diagnostics["hover"] = hover
    fit.plot_data = {"m_az": cfg.total_mass * np.asarray(log.accel)[..., 2], "hover_mask": hm,
                     "x": (np.sum(np.asarray(log.rotor_speed) ** 2, axis=-1) if fit.inputs == "speed"
                           else np.mean(np.asarray(log.rotor_pwm), axis=-1)),
                     "x_label": "sum n_i^2 [(rev/s)^2]" if fit.inputs == "speed" else "mean rotor PWM (log units)",
                     "prior_pwm": (cfg.pwm.a, cfg.pwm.b, cfg.pwm.c)}
    if fit.inputs == "pwm":
        pw = np.asarray(log.rotor_pwm)[mf]
        hover["pwm_range_flown"] = [float(np.percentile(pw, 1)), float(np.percentile(pw, 99))]
    checks, warn = plausibility(fit.vehicle, fit.inputs, fit.values, fit.accel_bias, hover, opts.bias_bound, fixed)
    fit.plausibility = checks
    fit.warnings.extend(warn)
    bal = fit.diagnostics.get("balance") or {}
    misfit = balance_warning(bal, cfg.arm_length, com_given=opts.com_offset) if bal else None
    if misfit and "C_Q" in fit.written:
        # the moment model does not fit: its C_Q is not trusted either (the config keeps its own)
        fit.written.pop("C_Q")
        fit.vehicle = fitted_vehicle(cfg, fit.written)
        fit.warnings.append("C_Q is not written: the moment balance it comes from does not fit (the vehicle config "
                            "keeps its C_Q)")
    reasons = []
    if not fit.optimiser_converged:
        status = "not-converged"
        reasons.append("the optimiser stopped before convergence")
    elif remaining:
        status = "unidentifiable"
        for p in remaining:
            rho = "n/a" if p["rho"] is None else f"{p['rho']:+.4f}"
            reasons.append(f"the data cannot separate {p['pair'][0]} from {p['pair'][1]} (rho = {rho}; {p['rule']})")
    elif warn:
        status = "implausible"
        reasons.extend(warn)
    elif misfit:
        status = "misfit"
        pulled = opts.ct_from == "joint" and not opts.force_only
        reasons.append("the roll/pitch moment balance does not fit (" + (
            "and --ct-from joint lets it pull C_T" if pulled else
            "C_T comes from the force rows and passes the checks") +
            "); C_Q from this moment model is not written (the vehicle config keeps its C_Q)")
    else:
        status = "converged"
    fit.status, fit.status_reasons = status, reasons
    if status == "unidentifiable":
        fit.warnings.extend(r for r in reasons if r not in fit.warnings)


def _max_corr(names, corr) -> dict | None:
    if corr is None or len(names) < 2:
        return None
    c = np.where(np.eye(len(names), dtype=bool), -1.0, np.abs(np.nan_to_num(np.asarray(corr), nan=1.0)))
    i, j = np.unravel_index(np.argmax(c), c.shape)
    return {"pair": [names[i], names[j]], "rho": float(np.asarray(corr)[i, j])}


def _bias_array(th, lay, inputs, E, opts=None):
    ax = bias_axes(inputs, opts)
    b = np.zeros((E, 3))
    b[:, list(ax)] = th[lay["bias"]].reshape(E, len(ax))
    return b[:, None, :]


class _PreparedView:
    """A Prepared with the final data (weights, masks) swapped in."""

    def __init__(self, prep: Prepared, data: FitData):
        self.__dict__.update(prep.__dict__)
        self.data = data


PreparedView = _PreparedView
__all__ = ["FitOptions", "SysidError", "ThrustFit", "fit_thrust", "prepare", "free_flight_mask", "make_fitter",
           "closed_form", "fitted_vehicle", "pwm_coeffs_from_normalised", "PwmMap"]
