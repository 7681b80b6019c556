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
    if inputs == "pwm":  # start from the vehicle's PWM map (in normalised form)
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


def fit_thrust(log: FlightLog, cfg: VehicleConfig | None = None, opts: FitOptions = FitOptions(),
               progress: Callable[[int, int, int, float], None] | None = None) -> ThrustFit:
    """Fit thrust/torque coefficients from the free-flight part of ``log``.

    ``progress(rounds_done, n_rounds, iterations, loss)`` is called between compiled
    chunks (the CLI drives a tqdm bar with it).
    """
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
        ax = bias_axes(inputs)
        b, sb = th[lay["bias"]].reshape(E, len(ax)), se_hac[lay["bias"]].reshape(E, len(ax))
        bias = [{"episode": e, "axes": ["xyz"[a] for a in ax], "value_m_s2": b[e].tolist(),
                 "stderr_m_s2": sb[e].tolist()} for e in range(E)]
    if inputs == "pwm":  # propagate to (a, b, c): linear map of (alpha, beta, gamma)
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
    m_acc = cfg.total_mass * (np.asarray(data.accel) - (0.0 if "bias" not in lay else _bias_array(th, lay, inputs, E)))
    f_in = m_acc - r_f
    dt_med = float(np.median(np.asarray(data.dt)))
    bal = {}
    if not opts.force_only and mm.any():
        dH = np.asarray(data.dH)
        bal = balance_check(m_acc, f_in, mf, dH, dH - r_m, mm, opts.window * dt_med, cfg.weight)
        w_bal = balance_warning(bal, cfg.arm_length)
        if w_bal:
            warnings.append(w_bal)
    written = {k: v for k, v in values.items() if not (k == "C_Q" and w_cq)}
    cf = None
    th_cf = closed_form(_PreparedView(prep, data_fit), kopts)
    if th_cf is not None:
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
    return ThrustFit(inputs, cnames, values, stderr, corr, res, samples, cf, iters, converged, history,
                     fitted_vehicle(cfg, written), stderr_robust=stderr_robust, timing=timing, r_f=r_f, r_m=r_m,
                     mask_f=mf, mask_m=mm, time=prep.time, warnings=warnings, accel_bias=bias,
                     diagnostics=diagnostics, written=written)


def _bias_array(th, lay, inputs, E):
    ax = bias_axes(inputs)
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
