"""Thrust fit, trust: identifiability at the solution, plausibility checks, the hover
consistency figure, and the status word (docs/sysid.md, "Identifiability and plausibility").

Identifiability.  The information matrix is the Hessian H of the weighted loss in the
normalised parameters u = theta / reference (``_model._scales``).  Scaled to unit
diagonal, S = D^-1/2 H D^-1/2 (D = diag H), its condition number is reported, and the
parameter correlations are those of H^-1.  The rule:

- a pair (i, j) is **collinear** when |rho_ij| > ``RHO_COLLINEAR`` (0.999: the pair's
  variance inflation 1 / (1 - rho^2) exceeds 500; one hover flight's C_T and z bias,
  where the total n^2 varies by less than 4.5 % of its mean);
- it is **nearly collinear** when |rho_ij| > ``RHO_NEAR`` (0.99) and the accelerometer
  bias of the pair is beyond what the IMU can have (``bias_bound``): the data separate
  them only through model misfit, which the bias then absorbs.

An accelerometer bias axis in such a pair with a thrust parameter is held at 0 (its
prior) by default and the fit repeated (``FitOptions.bias_auto``; ``--fit-accel-bias``
fits it anyway, ``--no-accel-bias`` never fits it).  A collinear pair that remains (two
thrust parameters, e.g. the PWM quadratic's terms on a narrow PWM range, or a bias the
user forced) makes the status ``unidentifiable``.

Status words (``_assess.assess``), first that applies: ``not-converged`` (the optimiser
stopped), ``unidentifiable``, ``implausible`` (a plausibility check failed), ``misfit``
(the roll/pitch moment balance disagrees with the force balance: C_T from the force
rows, C_Q not written), ``converged``.
"""

from __future__ import annotations

import numpy as np

from cio_jax.model import GRAVITY, thrust_to_weight

RHO_COLLINEAR = 0.999
RHO_NEAR = 0.99
# Plausibility bounds (stated in docs/sysid.md with their sources)
TW_MIN, TW_MAX = 1.1, 15.0          # thrust-to-weight of a vehicle that flew (control margin .. racing quads)
HOVER_REL_MAX = 0.05                # |C_T / C_T,hover - 1| (or the PWM map's thrust at hover vs m g)
HOVER_GYRO_MAX = 1.0                # [rad/s] hover samples: |gyro| below this ...
HOVER_ACCEL_REL = 0.1               # ... and | |a| / g - 1 | below this


def information(Hu: np.ndarray) -> dict:
    """Correlations (from H^-1) and the condition number of the unit-diagonal information.

    Args:
        Hu: (P, P) the information (Hessian of the loss in the normalised parameters).

    Returns:
        ``{"corr": (P, P), "condition_number": float}`` (NaN / inf when H is not
        finite with a positive diagonal).
    """
    P = Hu.shape[0]
    d = np.diag(Hu).copy()
    if P == 0:
        return {"corr": np.zeros((0, 0)), "condition_number": 1.0}
    ok = np.all(np.isfinite(Hu)) and np.all(d > 0)
    if not ok:
        return {"corr": np.full((P, P), np.nan), "condition_number": float("inf")}
    S = Hu / np.sqrt(np.outer(d, d))
    ev = np.linalg.eigvalsh(0.5 * (S + S.T))
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    try:
        C = np.linalg.inv(S)
        c = np.sqrt(np.clip(np.diag(C), 1e-300, None))
        corr = C / np.outer(c, c)
    except np.linalg.LinAlgError:
        corr = np.full((P, P), np.nan)
    return {"corr": corr, "condition_number": cond}


def is_bias(name: str) -> bool:
    return name.startswith("bias_")


def pairs(names, corr: np.ndarray, theta: np.ndarray, bias_bound: float) -> list[dict]:
    """Pairs the rule says the data cannot separate, most correlated first."""
    out = []
    P = len(names)
    for i in range(P):
        for j in range(i + 1, P):
            r = float(corr[i, j])
            if not np.isfinite(r):
                out.append({"pair": [names[i], names[j]], "rho": None, "rule": "singular information"})
                continue
            big = [names[k] for k in (i, j) if is_bias(names[k]) and abs(theta[k]) > bias_bound]
            if abs(r) > RHO_COLLINEAR:
                out.append({"pair": [names[i], names[j]], "rho": r, "rule": f"|rho| > {RHO_COLLINEAR}"})
            elif abs(r) > RHO_NEAR and big:
                out.append({"pair": [names[i], names[j]], "rho": r,
                            "rule": f"|rho| > {RHO_NEAR} with {big[0]} beyond the IMU bound {bias_bound:g} m/s^2"})
    return sorted(out, key=lambda p: -abs(p["rho"]) if p["rho"] is not None else -2.0)


def bias_axes_to_fix(found: list[dict]) -> dict[int, dict]:
    """Bias axes (0, 1, 2) in a pair with a thrust parameter (not another bias): axis -> the pair."""
    out: dict[int, dict] = {}
    for p in found:
        a, b = p["pair"]
        if is_bias(a) == is_bias(b):
            continue
        bias = a if is_bias(a) else b
        ax = "xyz".index(bias[len("bias_")])
        out.setdefault(ax, p)
    return out


def hover_samples(accel: np.ndarray, gyro: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Used force samples that look like hover: small rates, |a| near g (raw accelerometer)."""
    an = np.linalg.norm(accel, axis=-1)
    h = mask & (np.linalg.norm(gyro, axis=-1) < HOVER_GYRO_MAX) & (np.abs(an / GRAVITY - 1.0) < HOVER_ACCEL_REL)
    return h if h.sum() >= max(10, 0.05 * mask.sum()) else mask


def hover_check_speed(cfg, rotor_speed: np.ndarray, hmask: np.ndarray, c_t: float) -> dict:
    """The least-squares hover figure C_T,hover = m g / mean(sum n^2) over hover samples,
    the fitted C_T against it, and the hover speed the fitted C_T implies against the logged one."""
    n2 = np.sum(rotor_speed**2, axis=-1)[hmask]
    ct_h = float(cfg.total_mass * GRAVITY / np.mean(n2))
    R = cfg.n_rotors
    n_log = float(np.sqrt(np.mean(n2) / R))                       # RMS rotor speed in hover [rev/s]
    n_fit = float(np.sqrt(cfg.total_mass * GRAVITY / (R * c_t))) if c_t > 0 else float("nan")
    return {"C_T_hover": ct_h, "hover_samples": int(hmask.sum()), "C_T_rel_to_hover": float(c_t / ct_h - 1.0),
            "logged_hover_speed_rev_s": n_log, "fitted_hover_speed_rev_s": n_fit,
            "speed_rel": float(n_fit / n_log - 1.0) if np.isfinite(n_fit) else float("nan"),
            "sum_n2_cv": float(np.std(n2) / np.mean(n2))}


def hover_check_pwm(cfg, thrust_total: np.ndarray, hmask: np.ndarray) -> dict:
    """PWM inputs: the fitted map's total thrust over hover samples against m g."""
    t = thrust_total[hmask]
    w = cfg.total_mass * GRAVITY
    return {"hover_samples": int(hmask.sum()), "mean_thrust_N": float(np.mean(t)), "weight_N": float(w),
            "thrust_rel_to_weight": float(np.mean(t) / w - 1.0), "thrust_cv": float(np.std(t) / np.mean(t))}


def plausibility(cfg_fit, inputs: str, values: dict, bias: list | None, hover: dict, bias_bound: float,
                 fixed: dict) -> tuple[dict, list[str]]:
    """The checks (each with its bound) and the warnings of those that fail."""
    checks, warn = {}, []
    if bias:
        worst = max(((abs(v), e["episode"], ax, v) for e in bias for ax, v in zip(e["axes"], e["value_m_s2"])),
                    default=None)
        if worst is not None:
            ok = worst[0] <= bias_bound
            checks["accel_bias"] = {"max_abs_m_s2": worst[0], "bound_m_s2": bias_bound, "ok": ok}
            if not ok:
                warn.append(f"the fitted accelerometer bias on {worst[2]} (episode {worst[1]}) is {worst[3]:+.3g} m/s^2, "
                            f"beyond what a consumer MEMS IMU has (|b| <= {bias_bound:g} m/s^2): the bias is "
                            f"absorbing a thrust-model misfit, and C_T with it; --no-accel-bias holds it at 0")
    extra = ""
    if inputs == "speed":
        tw = float(thrust_to_weight(cfg_fit))
        what = f"rotor.max_speed = {cfg_fit.max_rotor_speed:g} rev/s"
    else:
        p = cfg_fit.pwm
        tmax = p.a * p.pwm_max**2 + p.b * p.pwm_max + p.c
        tw = float(cfg_fit.n_rotors * tmax / (cfg_fit.total_mass * GRAVITY))
        what = f"pwm_max = {p.pwm_max:g}"
        if hover and "pwm_range_flown" in hover:
            lo, hi = hover["pwm_range_flown"]
            extra = (f"; the quadratic was fitted over the PWM range flown, {lo:.0f} .. {hi:.0f}, and extrapolates "
                     "badly beyond it: fit the map on a thrust stand (cio sysid stand) or fly a wider throttle range")
    ok = TW_MIN <= tw <= TW_MAX
    checks["thrust_to_weight"] = {"value": tw, "range": [TW_MIN, TW_MAX], "ok": ok}
    if not ok:
        side = "cannot lift its weight with a control margin" if tw < TW_MIN else "is implausibly strong"
        warn.append(f"the fitted vehicle config (from this fit) {side}: thrust-to-weight {tw:.3g} at {what} "
                    f"(a vehicle that flew has {TW_MIN:g} .. {TW_MAX:g}){extra}")
    if inputs == "speed" and hover:
        rel = hover["C_T_rel_to_hover"]
        ok = abs(rel) <= HOVER_REL_MAX
        checks["hover"] = {"C_T_rel_to_hover": rel, "bound": HOVER_REL_MAX, "ok": ok}
        if not ok:
            warn.append(f"the fitted C_T = {values['C_T']:.4g} is {100 * rel:+.1f} % from the hover figure "
                        f"m g / mean(sum n^2) = {hover['C_T_hover']:.4g} ({hover['hover_samples']} hover samples): "
                        f"it hovers the vehicle at {hover['fitted_hover_speed_rev_s']:.1f} rev/s, the log at "
                        f"{hover['logged_hover_speed_rev_s']:.1f} rev/s (mass {cfg_fit.total_mass:g} kg)")
    elif inputs == "pwm" and hover:
        rel = hover["thrust_rel_to_weight"]
        ok = abs(rel) <= HOVER_REL_MAX
        checks["hover"] = {"thrust_rel_to_weight": rel, "bound": HOVER_REL_MAX, "ok": ok}
        if not ok:
            warn.append(f"the fitted PWM map gives {hover['mean_thrust_N']:.4g} N in hover, the weight is "
                        f"{hover['weight_N']:.4g} N ({100 * rel:+.1f} %, {hover['hover_samples']} hover samples)")
    return checks, warn
