"""Drag identification: rotor drag (mu, PX4's EKF2_MCOEF) and body C_d A from a log with a
velocity reference (docs/sysid.md, "Drag fitting").

Measurement model, body x-y rows (the inputs: ``_drag_inputs``), per sample (model.drag):

    a_xy - f_in,xy / m_t = k_r F_r,xy + sum_axis D_axis F_b,axis + b_xy (+ noise)

with F_r = rotor_drag(k_r = 1, n, v, omega) / m_t (each hub's velocity perpendicular to
its axis, times |n_i|), F_b,x = -|v| v_x / m_t (and y), D = 1/2 rho C_d A per axis, b a
constant accelerometer bias per episode and axis, and v the body-frame velocity of the
reference (the truth's body velocity, or a world-frame reference rotated by the log's
attitude); still air is assumed.  Linear in (k_r, D_x, D_y, b): weighted least squares
with reweighting and outlier rounds, the thrust fit's identifiability rule on the
information matrix (``_ident``), Newey-West (HAC) standard errors (``_stats``).
"""

from __future__ import annotations

import numpy as np

from cio_jax.geometry import hover_speed
from cio_jax.io import FlightLog
from cio_jax.model import VehicleConfig, hover_mu, rotor_drag
from cio_jax.sysid._drag_inputs import body_velocity, free_samples, rotor_speeds, world_from_body
from cio_jax.sysid._drag_tilt import NAMES as TILT_NAMES
from cio_jax.sysid._drag_tilt import THRUST_AXIS_PLAUSIBLE, add_tilt, decide, rest_rows
from cio_jax.sysid._drag_wind import WIND_ITER, wind_columns, wind_estimate, wind_result
from cio_jax.sysid._drag_types import (BCOEF_DEFAULT, MU_DEFAULT, MU_MAX, REL_SE, SIGNIFICANT, DragFit,
                                       DragOptions)
from cio_jax.sysid._ident import RHO_COLLINEAR, information, is_bias, pairs
from cio_jax.sysid._prepare import _dilate
from cio_jax.sysid._stats import _bartlett_meat, hac_lags
from cio_jax.sysid._types import SysidError

AXES = "xy"


# --------------------------------------------------------------------------- least squares

def _columns(cfg: VehicleConfig, log: FlightLog, n, v, opts: DragOptions, R=None, v_body=None):
    """y (E, T, 2) and the columns (E, T, 2, P) with their names: rotor, body x, body y, biases and,
    with R (world-from-body, for ``opts.wind``), k_r times the wind per episode; ``v_body``: the
    air velocity the body columns see (default v)."""
    p = cfg.params()
    m = cfg.total_mass
    gyro = np.nan_to_num(np.asarray(log.gyro, np.float64))
    vv, nn = np.nan_to_num(v), np.nan_to_num(n)
    p1 = p._replace(drag_rotor=p.drag_rotor * 0 + 1.0)
    f_r = np.asarray(rotor_drag(p1, nn, vv, gyro))[..., :2] / m
    vv = vv if v_body is None else np.nan_to_num(v_body)
    speed = np.linalg.norm(vv, axis=-1)
    E, T = log.time.shape
    cols, names = [f_r], ["k_r"]
    for a in range(2):
        c = np.zeros((E, T, 2))
        c[..., a] = -speed * vv[..., a] / m
        cols.append(c)
        names.append(f"drag_body_{AXES[a]}")
    if opts.accel_bias:
        for a in range(2):
            for e in range(E):
                c = np.zeros((E, T, 2))
                c[e, :, a] = 1.0
                cols.append(c)
                names.append(f"bias_{AXES[a]}" + (f"[{e}]" if E > 1 else ""))
    if R is not None:                                         # a_rotor(v - w_b) = a_rotor(v) - k_r F0(R^T w)
        cols_w, names_w = wind_columns(p1, nn, R, m)
        cols += cols_w
        names += names_w
    thrust = float(cfg.c_t) * np.einsum("etr,ri->eti", nn**2, np.asarray(p.rotor_axis))[..., :2]
    y = np.asarray(log.accel, np.float64)[..., :2] - thrust / m
    return y, np.stack(cols, axis=-1), names


def _solve(y, X, mask, sig, active, offset):
    """Weighted least squares over mask with columns ``active``; ``offset`` (E, T, 2) held terms."""
    w = mask[..., None] / sig[None, None, :]
    A = (X[..., active] * w[..., None]).reshape(-1, len(active))
    b = ((y - offset) * w).reshape(-1)
    scale = np.sqrt(np.sum(A * A, axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    th = np.linalg.lstsq(A / scale, b, rcond=None)[0] / scale
    theta = np.zeros(X.shape[-1])
    theta[active] = th
    r = y - offset - np.einsum("etap,p->eta", X, theta)
    return theta, np.where(mask[..., None], r, 0.0), A


def _robust(r, mask):
    x = r[mask]
    if x.shape[0] < 3:
        return np.ones(2)
    s = 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)
    return np.maximum(np.maximum(s, 0.1 * np.sqrt(np.mean(x * x, axis=0))), 1e-9)


def _round_fit(y, X, base, active, offset, opts, guard):
    """Reweighting and outlier rounds; the final weighted fit, its covariances and lags."""
    sig, mask = np.ones(2), base.copy()
    for k in range(opts.rounds):
        theta, r, _ = _solve(y, X, mask, sig, active, offset)
        sig = _robust(r, mask)
        if k < opts.rounds - 1:
            r_all = y - offset - np.einsum("etap,p->eta", X, theta)
            bad = np.any(np.abs(np.where(base[..., None], r_all, 0.0)) > opts.outlier_sigma * sig, axis=-1)
            mask = base & ~_dilate(bad, guard)
    theta, r, A = _solve(y, X, mask, sig, active, offset)
    N, P = int(mask.sum()), len(active)
    sig = np.maximum(np.sqrt(np.sum(r * r, axis=(0, 1)) / max(1, N - P / 2)), 1e-9)
    theta, r, A = _solve(y, X, mask, sig, active, offset)
    H = A.T @ A
    try:
        cov = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        cov = np.full((P, P), np.nan)
    lags = opts.hac_lags if opts.hac_lags is not None else hac_lags(r, mask)
    Xa = X[..., active] * (mask[..., None] / sig[None, None, :])[..., None]
    s = np.einsum("etap,eta->etp", Xa, r / sig)
    cov_hac = cov @ _bartlett_meat(s, lags) @ cov
    return dict(theta=theta, r=r, mask=mask, sig=sig, H=H, cov=cov, cov_hac=cov_hac, lags=int(lags))


# --------------------------------------------------------------------------- the fit

def fit_drag(log: FlightLog, cfg: VehicleConfig | None = None, opts: DragOptions = DragOptions()) -> DragFit:
    """Fit rotor drag (mu at hover) and, where the data separate them, the body C_d A on x and y.

    Args:
        log: a flight log with a velocity reference (truth, motion capture or a flight
            stack's GPS-aided estimate) and an attitude when that reference is in the
            world frame.
        cfg: the vehicle config; default the one stored in the log.
        opts: the fit's options (``DragOptions``).

    Returns:
        The ``DragFit`` (values, standard errors, identifiability, status, residuals).

    Raises:
        SysidError: no vehicle, no velocity reference, no valid reference sample, or no
            free flight (each naming the field and the counts).
    """
    if cfg is None:
        if not log.vehicle_toml:
            raise SysidError("the log has no vehicle config and none was given; drag fitting needs the mass and "
                             "rotor layout (a vehicle config)", field="/@vehicle_toml")
        cfg = log.vehicle()
    v, v_ok, vsrc = body_velocity(log, opts.velocity, opts.reference_delay_s)
    if opts.reference_delay_s and not vsrc.startswith("truth"):
        vsrc += f", read {opts.reference_delay_s:g} s ahead (its delay)"
    if not v_ok.any():
        frac = "" if log.reference is None or log.reference.velocity_valid is None else (
            " (valid per component: " + ", ".join(
                f"{c} {100 * float(np.mean(log.reference.velocity_valid[..., i])):.0f} %" for i, c in enumerate("xyz"))
            + "; PX4's vehicle_local_position has no valid horizontal velocity without GPS fusion: "
              "the px4_ulog_gps mapping reads the receiver's own velocity)")
        raise SysidError(f"no sample with a valid velocity reference ({vsrc}){frac}", field="/reference/velocity_valid")
    n, nsrc = rotor_speeds(log, cfg, opts.rotors)
    mask, flags = free_samples(log, cfg, opts)
    flags["reference invalid"] = int((mask & ~v_ok).sum())
    ok = np.all(np.isfinite(np.asarray(log.accel)[..., :2]), -1) & np.all(np.isfinite(n), -1)
    base = mask & v_ok & ok
    flags["used (before outlier rounds)"] = int(base.sum())
    if base.sum() < 10:
        reasons = ", ".join(f"{k}: {c}" for k, c in flags.items() if k not in ("total", "free flight") and c)
        hint = ""
        if opts.rotor_gate and flags.get("rotors idle", 0) == flags["total"]:
            hint = (f"; every sample has a rotor the vehicle {cfg.name!r} calls idle (below "
                    f"{100 * opts.min_input_frac:g} % of hover by its rotor speed or [rotor.pwm] map): is it this "
                    "vehicle? (rotor_gate=False gates by the log's flight mode alone)")
        raise SysidError(f"no free-flight samples with a valid velocity reference ({flags['total']} samples; "
                         f"{reasons}); drag fitting needs flight without contact{hint}", field="/mode")
    dt = float(np.median(np.diff(log.time, axis=1))) if log.n_steps > 1 else 0.01
    guard = int(round(opts.guard_s / dt)) if dt > 0 else 0
    R = world_from_body(log) if opts.wind else None
    p = cfg.params()
    prior = [float(x) for x in np.asarray(p.drag_body)[:2]]
    # the scale a body term must be determined to (REL_SE of it): the vehicle's, else EKF2_BCOEF's default
    d_ref = [prior[a] if prior[a] > 0 else 0.5 * cfg.air_density * cfg.total_mass / BCOEF_DEFAULT for a in range(2)]
    y, X, names = _columns(cfg, log, n, v, opts, R)
    tilt = _tilt(log, cfg, opts, y, X, names, base, v, v_ok, prior, guard)
    rows = base | tilt["rest"]
    y, X, names = _tilted(y, X, names, log, base, tilt)
    st = _rules(y, X, names, rows, prior, d_ref, opts, guard, cfg)
    for _ in range(WIND_ITER if opts.wind else 0):           # the body drag sees the air velocity v - R^T w
        w = wind_estimate(st["res"]["theta"], names, log.n_episodes)
        v_air = v - np.einsum("etji,ej->eti", R, np.pad(w, ((0, 0), (0, 1))))
        y, X, names = _tilted(*_columns(cfg, log, n, v, opts, R, v_body=v_air), log, base, tilt)
        st = _rules(y, X, names, rows, prior, d_ref, opts, guard, cfg)
    res, active = st["res"], st["active"]
    fit = _result(log, cfg, opts, res, st["info"], names, active, st["held_body"], st["held_bias"], st["rho_rb"],
                  st["first_pairs"], st["found"], flags, v, n, y, X, vsrc, nsrc, prior, tilt)
    held = [a for a in range(2) if 1 + a not in active and prior[a] > 0]
    if held:                                                  # what the held prior does to mu
        zero = _solve(y, X, res["mask"], res["sig"], active,
                      np.zeros_like(y) + sum(prior[a] * X[..., 1 + a] for a in range(2) if a not in held
                                             and 1 + a not in active))[0]
        fit.mu_body_zero = float(zero[0] / res["theta"][0] * fit.mu) if res["theta"][0] else float("nan")
    return fit


def _tilt(log, cfg, opts, y, X, names, base, v, v_ok, prior, guard) -> dict:
    """The thrust-axis decision (``_drag_tilt``): the rest rows, and per axis whether alpha is
    fitted (else held at the vehicle's value) from a preliminary fit of k_r, the biases and
    alpha with the body terms held."""
    held = [float(a) for a in cfg.drag_thrust_axis]
    E, T = log.time.shape
    none = {"rest": np.zeros((E, T), bool), "fit": [False, False], "held": held, "decision": {},
            "attitude": ""}
    if opts.thrust_axis == "hold" or not opts.accel_bias:
        why = "held (thrust_axis='hold')" if opts.thrust_axis == "hold" else "held (no accelerometer bias fitted)"
        return {**none, "decision": {a: {"fit": False, "reason": why} for a in "xy"}}
    rest, y_rest, src = rest_rows(log, base, v, v_ok, opts.use_truth)
    yt, Xt, nt = add_tilt(y, X, names, log, base, rest, y_rest)
    active = [0] + [i for i, k in enumerate(nt) if is_bias(k) or k.startswith("wind_") or k in TILT_NAMES]
    offset = np.zeros_like(yt) + sum(prior[a] * Xt[..., 1 + a] for a in range(2))
    res = _round_fit(yt, Xt, base | rest, active, offset, opts, guard)
    dec = decide(res["theta"], _se(res, active), information(res["H"])["corr"], nt, active, opts.thrust_axis,
                 RHO_COLLINEAR)
    for a in "xy":
        dec[a]["rest_samples"], dec[a]["rest_attitude"] = int(rest.sum()), src
    fit = [dec[a]["fit"] for a in "xy"]
    return {"rest": rest if any(fit) else none["rest"], "y_rest": y_rest, "fit": fit, "held": held,
            "decision": dec, "attitude": src}


def _tilted(y, X, names, log, base, tilt):
    """The rows with the fitted alpha columns and the rest rows; a held axis's alpha (the
    vehicle's) is taken off the free-flight rows (nothing changes where it is 0)."""
    fz = np.nan_to_num(np.asarray(log.accel, np.float64)[..., 2])
    if any(tilt["fit"]):
        y, X, names = add_tilt(y, X, names, log, base, tilt["rest"], tilt["y_rest"])
        drop = [names.index(TILT_NAMES[a]) for a in range(2) if not tilt["fit"][a]]
        X = np.delete(X, drop, axis=-1)
        names = [k for i, k in enumerate(names) if i not in drop]
    for a in range(2):
        if not tilt["fit"][a] and tilt["held"][a] != 0.0:
            y = y.copy()
            y[..., a] -= tilt["held"][a] * fz * base
    return y, X, names


def _rules(y, X, names, base, prior, d_ref, opts, guard, cfg) -> dict:
    """The fit with the identifiability rules applied in turn (docs/sysid.md, "Identifiability")."""
    active = [0, 1, 2] if opts.body != "hold" else [0]
    active += list(range(3, len(names)))
    held_body: dict[str, dict] = {}
    if opts.body == "hold":
        held_body = {AXES[a]: {"value_kg_m": prior[a], "reason": "held (body='hold')"} for a in range(2)}
    held_bias: list[dict] = []
    rho_rb: dict[str, float] = {}
    first_pairs = None
    for _ in range(6):                                        # each pass holds at most a few terms
        offset = sum(prior[a] * X[..., 1 + a] for a in range(2) if 1 + a not in active)
        offset = np.zeros_like(y) + offset
        res = _round_fit(y, X, base, active, offset, opts, guard)
        info = information(res["H"])
        an = [names[i] for i in active]
        found = pairs(an, info["corr"], res["theta"][active], opts.bias_bound)
        first_pairs = found if first_pairs is None else first_pairs
        for a in range(2):
            j = f"drag_body_{AXES[a]}"
            if j in an:
                rho_rb[AXES[a]] = float(info["corr"][0, an.index(j)])
        drop = set()
        for pr in found:                                      # a bias collinear with a drag term: held at 0
            a_, b_ = pr["pair"]
            if is_bias(a_) != is_bias(b_):
                bias = a_ if is_bias(a_) else b_
                drop.add(names.index(bias))
                held_bias.append({"parameter": bias, "held_at_m_s2": 0.0, **pr})
        if not drop and opts.body == "auto":
            se = _se(res, active)
            for a in range(2):
                j = names.index(f"drag_body_{AXES[a]}")
                if j not in active:
                    continue
                pr = next((q for q in found if set(q["pair"]) == {"k_r", names[j]}), None)
                val, s = res["theta"][j], se[active.index(j)]
                if pr is not None:
                    why = f"not separable from the rotor drag (rho = {pr['rho']:+.5f}; {pr['rule']})"
                elif not s <= REL_SE * d_ref[a]:
                    c2 = 2.0 / cfg.air_density
                    why = (f"the data determine C_d A only to +-{c2 * s:.2g} m^2 (fitted {c2 * val:.3g}), more than "
                           f"{100 * REL_SE:g} % of the {c2 * d_ref[a]:.3g} m^2 expected: the speed range cannot "
                           "separate the quadratic term from the linear one")
                else:
                    continue
                drop.add(j)
                held_body[AXES[a]] = {"value_kg_m": prior[a], "fitted_kg_m": float(val), "stderr_kg_m": float(s),
                                      "reason": why}
        if not drop:
            break
        active = [i for i in active if i not in drop]
    return dict(res=res, info=info, active=active, held_body=held_body, held_bias=held_bias, rho_rb=rho_rb,
                first_pairs=first_pairs, found=found)


def _se(res, active):
    d = np.sqrt(np.maximum(np.diag(res["cov"]), 0.0))
    h = np.sqrt(np.maximum(np.diag(res["cov_hac"]), 0.0))
    return np.where(np.isfinite(h), np.maximum(d, h), d)


def _result(log, cfg, opts, res, info, names, active, held_body, held_bias, rho_rb, first_pairs, found, flags,
            v, n, y, X, vsrc, nsrc, prior, tilt) -> DragFit:
    theta, mask = res["theta"], res["mask"] & ~tilt["rest"]          # mask: the free-flight rows
    an = [names[i] for i in active]
    se_w = np.sqrt(np.maximum(np.diag(res["cov"]), 0.0))
    se_h = np.sqrt(np.maximum(np.diag(res["cov_hac"]), 0.0))
    se = _se(res, active)
    values = {k: float(theta[i]) for k, i in zip(an, active)}
    stderr = {k: float(se[j]) for j, k in enumerate(an)}
    robust = {k: float(se_h[j]) for j, k in enumerate(an)}
    white = {k: float(se_w[j]) for j, k in enumerate(an)}
    p = cfg.params()
    m, R = cfg.total_mass, cfg.n_rotors
    n_h = float(hover_speed(m, cfg.c_t, float(np.sum(np.asarray(p.rotor_axis)[:, 2]))))
    k_r, k_se = values["k_r"], stderr["k_r"]
    mu, mu_se = k_r * R * n_h / m, k_se * R * n_h / m
    mu_logged = float(k_r * np.mean(np.sum(np.abs(n[mask]), -1)) / m)
    rho_air = cfg.air_density
    cda, cda_se = [None, None], [None, None]
    for a in range(2):
        k = f"drag_body_{AXES[a]}"
        if k in values:
            cda[a], cda_se[a] = 2.0 * values[k] / rho_air, 2.0 * stderr[k] / rho_air
        else:
            held_body.setdefault(AXES[a], {"value_kg_m": prior[a], "reason": "held"})
            held_body[AXES[a]]["cda_m2"] = 2.0 * prior[a] / rho_air
    reasons, warns, checks = [], [], {}
    remaining = [q for q in found if not any(is_bias(x) for x in q["pair"])]
    for q in remaining:
        reasons.append(f"{q['pair'][0]} and {q['pair'][1]} are not separable (rho = {q['rho']}; {q['rule']})")
    vh = np.linalg.norm(v[..., :2], axis=-1)[mask]
    speed = {"max": float(vh.max()), "rms": float(np.sqrt(np.mean(vh**2))), "p95": float(np.percentile(vh, 95))}
    mu_ref = float(hover_mu(p)) if cfg.drag_rotor > 0 else MU_DEFAULT
    if not (abs(k_r) >= SIGNIFICANT * k_se and mu_se <= REL_SE * mu_ref):
        what = (f"not distinguishable from 0 (< {SIGNIFICANT:g} sigma)" if not abs(k_r) >= SIGNIFICANT * k_se else
                f"determined only to more than {100 * REL_SE:g} % of the {mu_ref:.3g} 1/s expected")
        reasons.append(f"mu = {mu:.3g} +- {mu_se:.2g} 1/s is {what}: "
                       f"the flight's horizontal speed (RMS {speed['rms']:.2g} m/s, largest {speed['max']:.2g} m/s over "
                       f"{int(mask.sum())} samples) is too small to identify rotor drag; fly back and forth at a few m/s")
    ok = 0.0 < mu <= MU_MAX
    checks["mu"] = {"value": mu, "range_per_s": [0.0, MU_MAX], "ok": bool(ok)}
    if not ok:
        warns.append(f"mu = {mu:.3g} 1/s is outside 0 .. {MU_MAX:g} 1/s (PX4 EKF2_MCOEF's range; ducted rotors can "
                     "exceed it)")
    for a in range(2):
        if cda[a] is not None:
            ok = cda[a] >= -SIGNIFICANT * cda_se[a]
            checks[f"cda_{AXES[a]}"] = {"value_m2": cda[a], "bound": ">= 0", "ok": bool(ok)}
            if not ok:
                warns.append(f"the body C_d A on {AXES[a]} came out negative ({cda[a]:.3g} +- {cda_se[a]:.2g} m^2)")
    alpha, alpha_se, alpha_held = [None, None], [None, None], {}
    for a, axis in enumerate("xy"):
        k = TILT_NAMES[a]
        if k in values:
            alpha[a], alpha_se[a] = values[k], stderr[k]
            ok = abs(alpha[a]) <= THRUST_AXIS_PLAUSIBLE
            checks[f"thrust_axis_{axis}"] = {"value": alpha[a], "bound": THRUST_AXIS_PLAUSIBLE, "ok": bool(ok)}
            if not ok:
                warns.append(f"the thrust axis's {axis} offset {alpha[a]:+.3g} is outside +-{THRUST_AXIS_PLAUSIBLE:g} "
                             f"({np.degrees(np.arctan(THRUST_AXIS_PLAUSIBLE)):.1f} deg): not a mounting error")
        else:
            d = tilt["decision"].get(axis, {})
            alpha_held[axis] = {"value": tilt["held"][a], "reason": d.get("reason", "held")}
            if "stderr" in d:
                alpha_held[axis].update(fitted=d["value"], stderr=d["stderr"], rho_bias=d["rho_bias"],
                                        rest_samples=d["rest_samples"], rest_attitude=d["rest_attitude"])
    wind = None
    if opts.wind:
        wind = wind_result(theta, (res["cov"], res["cov_hac"]), names, active, log.n_episodes)
    bias = None
    if opts.accel_bias:
        bias = [{"parameter": k, "value_m_s2": values.get(k, 0.0), "stderr_m_s2": stderr.get(k),
                 "held": k not in values} for k in names if is_bias(k)]
        worst = max((abs(b["value_m_s2"]) for b in bias), default=0.0)
        ok = worst <= opts.bias_bound
        checks["accel_bias"] = {"max_abs_m_s2": worst, "bound_m_s2": opts.bias_bound, "ok": bool(ok)}
        if not ok:
            warns.append(f"the fitted x-y accelerometer bias reaches {worst:.3g} m/s^2, beyond a consumer MEMS IMU's "
                         f"(|b| <= {opts.bias_bound:g} m/s^2): a misaligned IMU, or a misfit the bias absorbs")
    for b in held_bias:
        other = b["pair"][0] if b["pair"][1] == b["parameter"] else b["pair"][1]
        warns.append(f"{b['parameter']} held at 0 m/s^2: not separable from {other} (rho = {b['rho']:+.5f}; {b['rule']})")
    for a, h in sorted(held_body.items()):
        warns.append(f"body C_d A on {a} held at the vehicle's {h['cda_m2']:.3g} m^2: {h['reason']}; mu alone is fitted "
                     "on that axis")
    status = "unidentifiable" if reasons else ("implausible" if any(not c["ok"] for c in checks.values())
                                               else "converged")
    if status == "implausible":
        reasons = [w for w in warns if "outside" in w or "negative" in w or "bias reaches" in w]
    new_cda = tuple(cda[a] if cda[a] is not None else cfg.drag_body_cda[a] for a in range(2)) + (cfg.drag_body_cda[2],)
    if status == "unidentifiable":                            # nothing trustworthy to write
        fitted = cfg
        warns.append("the vehicle config keeps its [drag] values (the fit is unidentifiable)")
    else:
        fitted = cfg.replace(drag_rotor=max(k_r, 0.0), drag_body_cda=tuple(max(c, 0.0) for c in new_cda),
                             drag_thrust_axis=tuple(alpha[a] if alpha[a] is not None else tilt["held"][a]
                                                    for a in range(2)),
                             drag_sources=(f"fitted by cio_jax.sysid.fit_drag (mu = {mu:.4g} +- {mu_se:.2g} 1/s); "
                                           + (cfg.drag_sources or "")).strip())
    ident = {"rule": (f"a pair is not separable when |rho| > {RHO_COLLINEAR} (or > 0.99 with a bias beyond the IMU "
                      f"bound); a body term is fitted only when its standard error is <= {100 * REL_SE:g} % of the C_d A "
                      "expected (the vehicle's, else m / EKF2_BCOEF's default); mu is identified when >= "
                      f"{SIGNIFICANT:g} standard errors and its standard error <= {100 * REL_SE:g} % of the expected"),
             "names": an, "condition_number": info["condition_number"], "first_fit_pairs": first_pairs,
             "held_bias": held_bias, "held_body": held_body, "unidentified_pairs": remaining}
    r = res["r"]
    noise = [float(np.sqrt(np.mean(r[..., a][mask] ** 2))) for a in range(2)]
    pred = y - r
    samples = {**flags, "used": int(mask.sum()), "outliers": int(flags["used (before outlier rounds)"] - mask.sum())}
    if tilt["rest"].any():
        samples["rest (thrust-axis anchor)"] = int((res["mask"] & tilt["rest"]).sum())
    return DragFit(
        names=tuple(an), values=values, stderr=stderr, stderr_robust=robust, corr=info["corr"], mu=float(mu),
        mu_se=float(mu_se), mu_logged=mu_logged, k_r=k_r, k_r_se=k_se, cda=cda, cda_se=cda_se, cda_held=held_body,
        rho_rotor_body=rho_rb, noise=noise, status=status, status_reasons=reasons, warnings=warns,
        identifiability={**ident, "stderr_white": white}, plausibility=checks, samples=samples, speed=speed,
        velocity_source=vsrc, rotor_source=nsrc, hac_lags=res["lags"], vehicle=fitted, bias=bias, wind=wind,
        thrust_axis=alpha, thrust_axis_se=alpha_se, thrust_axis_held=alpha_held,
        plot_data={"time": np.asarray(log.time), "mask": mask, "a_xy": y, "pred_xy": np.where(mask[..., None], pred,
                   np.nan), "v_xy": v[..., :2], "residual": np.where(mask[..., None], r, np.nan)})
