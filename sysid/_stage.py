"""Thrust fit, one least-squares stage (the force stage, the moment stage or the joint
fit): prepare, optimise, Hessian and HAC errors, the report of the stage."""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from cio_jax.io import FlightLog
from cio_jax.model import VehicleConfig
from cio_jax.sysid._drag_moment import with_drag_moment
from cio_jax.sysid._ident import information, pairs
from cio_jax.sysid._model import (
    _physical, _scales, _theta, bias_axes, closed_form, fitted_vehicle, layout, param_names,
    pwm_coeffs_from_normalised,
)
from cio_jax.sysid._optimize import make_fitter, run_rounds
from cio_jax.sysid._prepare import prepare
from cio_jax.sysid._stats import (
    SIGMA_FLOOR_F, SIGMA_FLOOR_M, _rms_sigma, balance_check, balance_warning, cq_warning, hac_covariance, hac_lags,
    hessian_covariance,
)
from cio_jax.sysid._types import PWM_CENTER, PWM_HALF, FitData, FitOptions, Prepared, ThrustFit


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


def fit_stage(log: FlightLog, cfg: VehicleConfig | None, opts: FitOptions, progress=None,
               theta0: dict | None = None) -> ThrustFit:
    """One least-squares fit (the force stage, the moment stage, or the joint fit);
    ``theta0`` (name -> value) warm-starts the named parameters."""
    clock = time.perf_counter
    t_start = clock()
    prep, drag_note = with_drag_moment(prepare(log, cfg, opts), log, opts)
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
    diagnostics = {"hac_lags": int(lags), "balance": bal, "force_only": opts.force_only, "drag_moment": drag_note,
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
