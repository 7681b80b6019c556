"""Thrust fit, the assessment of a finished fit: the identifiability report, the
plausibility checks, the hover consistency figure and the status word."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cio_jax.io import FlightLog
from cio_jax.model import VehicleConfig, pwm_to_thrust
from cio_jax.sysid._ident import RHO_COLLINEAR, hover_check_pwm, hover_check_speed, hover_samples, plausibility
from cio_jax.sysid._model import fitted_vehicle
from cio_jax.sysid._stats import balance_warning
from cio_jax.sysid._types import FitOptions, ThrustFit


def assess(fit: ThrustFit, log: FlightLog, cfg: VehicleConfig, opts: FitOptions, fixed: dict,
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
