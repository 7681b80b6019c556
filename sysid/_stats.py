"""Thrust fit, statistics: residual scales, Hessian and HAC (Newey-West) standard errors,
and the diagnostics that turn into warnings (C_Q identifiability, force vs moment balance)."""

from __future__ import annotations

import numpy as np

from cio_jax.sysid._types import FitData

# Floors of the residual scales (noise-free synthetic data would give 0): [N], [N m s].
SIGMA_FLOOR_F, SIGMA_FLOOR_M = 1e-6, 1e-8


def hessian_covariance(Hu: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """cov(theta) = J H^-1 J^T (H: Hessian of the weighted loss in the normalised u)."""
    try:
        return jac @ np.linalg.inv(Hu) @ jac.T
    except np.linalg.LinAlgError:
        return np.full_like(Hu, np.nan)


def hac_lags(r: np.ndarray, mask: np.ndarray, max_frac: float = 0.1, level: float = 0.1) -> int:
    """Newey-West bandwidth for residuals r (E, T, k) on mask (E, T): the first lag at
    which the mean |autocorrelation| over axes falls below ``level``, and at least the
    usual rule floor(4 (N/100)^(2/9)); at most ``max_frac`` of an episode."""
    E, T, k = r.shape
    x = np.where(mask[..., None], r - np.nanmean(np.where(mask[..., None], r, np.nan), axis=(0, 1)), 0.0)
    n = int(mask.sum())
    rule = int(np.floor(4.0 * (max(n, 1) / 100.0) ** (2.0 / 9.0)))
    cap = max(1, int(max_frac * T))
    var = np.sum(x * x, axis=(0, 1))
    if n < 10 or np.any(var <= 0):
        return max(1, min(rule, cap))
    for lag in range(1, cap + 1):
        both = mask[:, lag:] & mask[:, :-lag]
        c = np.sum(x[:, lag:] * x[:, :-lag] * both[..., None], axis=(0, 1)) / var
        if np.mean(np.abs(c)) < level:
            return max(lag, rule) if rule <= cap else lag
    return cap


def _bartlett_meat(s: np.ndarray, L: int) -> np.ndarray:
    """sum_k s_k s_k^T + sum_{l=1..L} (1 - l/(L+1)) (Gamma_l + Gamma_l^T), along axis 1 of s (E, K, P)."""
    B = np.einsum("ekp,ekq->pq", s, s)
    for lag in range(1, min(L, s.shape[1] - 1) + 1):
        c = np.einsum("ekp,ekq->pq", s[:, :-lag], s[:, lag:])
        B = B + (1.0 - lag / (L + 1.0)) * (c + c.T)
    return B


def hac_covariance(cov: np.ndarray, jac, r_f, r_m, data: FitData, lags: int, window: int,
                   force_only: bool = False) -> np.ndarray:
    """Sandwich covariance cov B cov, B the Newey-West (Bartlett kernel) long-run
    covariance of the scores: force samples with ``lags`` lags, moment windows with
    ceil(lags / window) (at least 1: consecutive windows share an end sample, so their
    residuals are negatively correlated).  PSD by construction."""
    J_f, J_m = (np.asarray(x) for x in jac)
    sf, sm = np.asarray(data.sig_f), np.asarray(data.sig_m)
    wf = np.asarray(data.mask_f)[..., None] / sf**2 * r_f                 # (E, T, 3)
    s_f = np.einsum("etap,eta->etp", J_f, wf)
    B = _bartlett_meat(s_f, lags)
    if not force_only:
        wm = np.asarray(data.mask_m)[..., None] / sm**2 * r_m
        s_m = np.einsum("ewap,ewa->ewp", J_m, wm)
        B = B + _bartlett_meat(s_m, max(1, int(np.ceil(lags / window))))
    return cov @ B @ cov


def cq_warning(values: dict, stderr: dict, stderr_hac: dict) -> str | None:
    """A warning when C_Q is not positive or not distinguishable from zero (2 sigma)."""
    if "C_Q" not in values:
        return None
    v = values["C_Q"]
    s = max(stderr.get("C_Q", np.nan), stderr_hac.get("C_Q", 0.0))
    if not np.isfinite(v) or not np.isfinite(s):
        return f"C_Q is not identifiable from this log (value {v!r}, stderr {s!r}); the vehicle config keeps its C_Q"
    if v <= 0:
        return (f"C_Q came out non-positive ({v:.4g} +- {s:.2g}): the yaw moment balance does not support a drag "
                "torque (too little yaw excitation, or a yaw moment the model lacks); the vehicle config keeps its "
                "C_Q; C_T and the report are unaffected")
    if v < 2.0 * s:
        return (f"C_Q = {v:.4g} +- {s:.2g} is not distinguishable from 0 (< 2 sigma): too little yaw excitation; "
                "the vehicle config keeps its C_Q")
    return None


def balance_check(m_acc: np.ndarray, f_in: np.ndarray, mask_f: np.ndarray, dH: np.ndarray,
                  int_m_in: np.ndarray, mask_m: np.ndarray, window_s: float, weight: float) -> dict:
    """Do the force and moment balances agree on the thrust?

    Thrust scale k from the force rows alone (z: m_t a_z = k f_in,z) and from the roll
    and pitch moment windows alone (dH_xy = k int M_in,xy: the arms), each by least
    squares through the origin with its white-noise standard error; their difference
    in combined sigmas.  Also the mean roll/pitch moment residual, and the CoM offset
    it implies (a constant moment M = c x f_in, c = (-M_y, M_x) / (m g))."""
    out: dict = {}
    fz, yz = f_in[..., 2][mask_f], m_acc[..., 2][mask_f]
    if fz.size > 2 and np.sum(fz * fz) > 0:
        kf = float(np.sum(fz * yz) / np.sum(fz * fz))
        rf = yz - kf * fz
        out["k_force"] = kf
        out["k_force_se"] = float(np.sqrt(np.sum(rf * rf) / (fz.size - 1) / np.sum(fz * fz)))
    A, y = int_m_in[..., :2][mask_m].ravel(), dH[..., :2][mask_m].ravel()
    if A.size > 2 and np.sum(A * A) > 0:
        km = float(np.sum(A * y) / np.sum(A * A))
        rm = y - km * A
        out["k_moment"] = km
        out["k_moment_se"] = float(np.sqrt(np.sum(rm * rm) / (A.size - 1) / np.sum(A * A)))
        rm_xy = (dH[..., :2] - int_m_in[..., :2])[mask_m] / window_s                 # [N m] per window
        mean_m = rm_xy.mean(axis=0)
        se_m = rm_xy.std(axis=0) / np.sqrt(max(1, rm_xy.shape[0] - 1))
        out["mean_roll_pitch_moment_Nm"] = [float(x) for x in mean_m]
        out["mean_roll_pitch_moment_se_Nm"] = [float(x) for x in se_m]
        # the model lacks -c x f_in = (-c_y, c_x) F: c = (M_y, -M_x) / F, F ~ m g in flight
        out["implied_com_offset_m"] = [float(mean_m[1] / weight), float(-mean_m[0] / weight)]
        out["com_offset_sigma"] = float(np.hypot(*(mean_m / np.maximum(se_m, 1e-300))))
    if "k_force" in out and "k_moment" in out:
        d = out["k_force"] - out["k_moment"]
        out["disagreement_sigma"] = float(abs(d) / np.hypot(out["k_force_se"], out["k_moment_se"]))
        out["disagreement_rel"] = float(abs(d))
    return out


def balance_warning(b: dict, arm: float, com_given: bool = False, staged: bool = False) -> str | None:
    """A warning when the roll/pitch moment rows do not agree with the force rows.
    ``com_given``: the CoM offset is already fitted (not suggested again); ``staged``:
    C_T already comes from the force rows alone (said so, instead of suggesting it)."""
    if "disagreement_sigma" in b and b["disagreement_sigma"] > 3.0 and b["disagreement_rel"] > 0.02:
        tail = ("the thrust (C_T or the PWM map) is taken from the force rows alone (--ct-from joint would let the "
                "moment rows pull it)"
                if staged else "--ct-from force (or --force-only) takes C_T from the force balance alone")
        com = "" if com_given else "; --com-offset fits a centre-of-mass offset"
        return (f"the force and moment balances disagree: the force balance scales the thrust by "
                f"{b['k_force']:.4f} +- {b['k_force_se']:.4f}, the roll/pitch moment balance by {b['k_moment']:.4f} "
                f"+- {b['k_moment_se']:.4f} ({b['disagreement_sigma']:.1f} sigma): a centre-of-mass offset, unequal "
                f"motors, wrong rotor positions or an unmodelled motor lag; {tail}{com}")
    c = b.get("implied_com_offset_m")
    if not com_given and c is not None and np.hypot(*c) > 0.005 * arm and b["com_offset_sigma"] > 5.0:
        return (f"the roll/pitch moment balance needs a constant moment {b['mean_roll_pitch_moment_Nm']} N m, as a "
                f"centre-of-mass offset of ({1e3 * c[0]:.1f}, {1e3 * c[1]:.1f}) mm from the rotor centre would give; "
                "fit it with --com-offset")
    return None


def _robust_sigma(r: np.ndarray, m: np.ndarray, floor: float) -> np.ndarray:
    x = r[m.astype(bool)]
    if x.size == 0:
        return np.ones(r.shape[-1])
    s = 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)
    rms = np.sqrt(np.mean(x**2, axis=0))
    return np.maximum(np.maximum(s, 0.1 * rms), floor)


def _rms_sigma(r: np.ndarray, m: np.ndarray, dof_frac: float, floor: float) -> np.ndarray:
    x = r[m.astype(bool)]
    if x.size == 0:
        return np.ones(r.shape[-1])
    s = np.sqrt(np.sum(x**2, axis=0) / max(1.0, x.shape[0] * dof_frac))
    return np.maximum(s, floor)

