"""Drag fit, the thrust-axis offset (``DragOptions.thrust_axis``; docs/sysid.md, "Thrust axis").

A thrust axis that is not parallel to the IMU's z axis (IMU mounting, tilted motors, a bent
frame) puts a share of the thrust on the accelerometer's x and y: in free flight

    a_xy = drag + b_xy + alpha_xy f_z

with f_z the measured specific force on body z (the thrust over the mass) and alpha the
axis's x, y components per unit z.  In steady flight f_z stays near g, so alpha f_z and
the per-episode bias b are one constant: a flight alone separates them only through the
variation of the thrust.  What tells them apart is the rest on the ground: there the
specific force is exactly the gravity of the attitude, a = |a| R^T e_z + b (static
equilibrium: the ground takes any thrust's sideways share), with no alpha term.  So the
fit adds **rest rows** (not free flight, a valid reference speed below ``REST_SPEED``,
rates below ``REST_GYRO``, |a| within ``REST_ACCEL`` of g, an attitude: the log's
``/imu/attitude``, else the truth's, else the reference's) with the bias columns only:
the bias is the one the rest shows (the one an INS learns on the ground with a tilt aid),
and alpha is the in-flight excess over it per unit thrust.

``decide`` runs a preliminary fit (k_r, the biases, alpha, the body terms held) and keeps
alpha per axis only where the rule of the other terms says the data determine it: no
|rho(alpha, bias)| above ``RHO_COLLINEAR`` and a standard error at most
``THRUST_AXIS_SE``.  Where alpha is held, the rest rows and alpha columns are dropped and
the fit is the one without them, number for number.
"""

from __future__ import annotations

import numpy as np

from cio_jax.geometry import quat_to_rot
from cio_jax.io import FlightLog

#: rest rows: the reference speed [m/s], body rates [rad/s] and | |a| - g | [m/s^2] below these
REST_SPEED = 0.1
REST_GYRO = 0.05
REST_ACCEL = 0.5
#: alpha is fitted only when its standard error is at most this (0.0029 rad: 0.05 m/s^2 of
#: specific force at hover, the drag measurement's own model sigma)
THRUST_AXIS_SE = 0.005
#: plausibility: |alpha| above this (5.7 degrees) is not a mounting error
THRUST_AXIS_PLAUSIBLE = 0.1
NAMES = ("thrust_axis_x", "thrust_axis_y")
_G = 9.81


def _attitude(log: FlightLog):
    """(E, T, 4) the attitude for the rest rows and what it is, or (None, reason)."""
    cands = [(log.attitude, "/imu/attitude")]
    if log.truth is not None:
        cands.append((log.truth.quat, "/truth/quat"))
    if log.reference is not None and log.reference.quat is not None:
        cands.append((log.reference.data("quat"), "the reference's attitude"))
    for q, name in cands:
        if q is None:
            continue
        q = np.asarray(q, np.float64)
        if name == "/imu/attitude" and log.attitude_valid is not None:
            q = np.where(np.asarray(log.attitude_valid, bool)[..., None], q, np.nan)
        if np.isfinite(q).any():
            return q, name
    return None, "the log has no attitude (/imu/attitude, /truth/quat or a reference attitude)"


def rest_rows(log: FlightLog, free: np.ndarray, v: np.ndarray, v_ok: np.ndarray, use_truth: bool = True):
    """The rest samples and their x, y rows ``a_xy - |a| (R^T e_z)_xy`` (module doc).

    Args:
        log: the flight log.
        free: (E, T) the free-flight mask (rest rows are outside it).
        v: (E, T, 3) the reference's body velocity; v_ok its validity.
        use_truth: leave out truth ``in_collision`` samples.

    Returns:
        ``(rest (E, T) bool, y_rest (E, T, 2), source)``: source names the attitude used,
        or why there are no rest rows.
    """
    E, T = log.time.shape
    q, src = _attitude(log)
    if q is None:
        return np.zeros((E, T), bool), np.zeros((E, T, 2)), src
    a = np.asarray(log.accel, np.float64)
    w = np.asarray(log.gyro, np.float64)
    an = np.linalg.norm(a, axis=-1)
    R = quat_to_rot(np.where(np.isfinite(q), q, np.array([1.0, 0.0, 0.0, 0.0])))
    up = R[..., 2, :]                                           # R^T e_z in the body frame
    y = a[..., :2] - an[..., None] * up[..., :2]
    with np.errstate(invalid="ignore"):
        rest = (~np.asarray(free, bool) & np.asarray(v_ok, bool) & np.all(np.isfinite(q), -1)
                & np.all(np.isfinite(a), -1) & np.all(np.isfinite(w), -1)
                & (np.linalg.norm(np.nan_to_num(v), axis=-1) < REST_SPEED)
                & (np.linalg.norm(np.nan_to_num(w), axis=-1) < REST_GYRO) & (np.abs(an - _G) < REST_ACCEL))
    if use_truth and log.truth is not None and log.truth.in_collision is not None:
        rest &= ~np.asarray(log.truth.in_collision, bool)
    return rest, np.where(rest[..., None], y, 0.0), src


def add_tilt(y, X, names, log: FlightLog, free, rest, y_rest):
    """The rows with the alpha columns (f_z on free-flight rows, 0 at rest) and the rest rows
    (y = ``y_rest``, every column but the biases 0).

    Returns:
        ``(y, X, names)``.
    """
    fz = np.nan_to_num(np.asarray(log.accel, np.float64)[..., 2]) * np.asarray(free, bool)
    E, T = fz.shape
    cols = []
    for a in range(2):
        c = np.zeros((E, T, 2))
        c[..., a] = fz
        cols.append(c)
    X = np.concatenate([X, np.stack(cols, axis=-1)], axis=-1)
    names = list(names) + list(NAMES)
    keep = np.array([n.startswith("bias_") for n in names])
    X = np.where(rest[..., None, None] & ~keep, 0.0, X)
    y = np.where(rest[..., None], y_rest, y)
    return y, X, names


def decide(theta, se, corr, names, active, mode: str, rho_max: float) -> dict:
    """Which alpha axes the data determine (module doc).

    Args:
        theta: the preliminary fit's parameters (all columns); se: the active ones' errors.
        corr: the active parameters' correlation; names: all column names; active: indices.
        mode: ``"auto"`` or ``"fit"``.
        rho_max: the collinearity bound (``RHO_COLLINEAR``).

    Returns:
        axis ("x"/"y") -> ``{"fit": bool, "value", "stderr", "reason"}``.
    """
    an = [names[i] for i in active]
    out = {}
    for a, axis in enumerate("xy"):
        j = an.index(NAMES[a])
        val, s = float(theta[active[j]]), float(se[j])
        rho = [(an[k], float(corr[j, k])) for k in range(len(an)) if an[k].startswith(f"bias_{axis}")]
        worst = max(rho, key=lambda r: abs(r[1]) if np.isfinite(r[1]) else np.inf, default=(None, 0.0))
        why = ""
        if not (np.isfinite(worst[1]) and abs(worst[1]) <= rho_max):
            why = (f"not separable from the accelerometer bias ({worst[0]}, rho = {worst[1]:+.5f}): no rest on the "
                   "ground with an attitude, and the thrust varies too little in flight")
        elif not s <= THRUST_AXIS_SE:
            why = (f"the data determine it only to +-{s:.2g} (fitted {val:+.3g}), more than {THRUST_AXIS_SE:g} "
                   f"({THRUST_AXIS_SE * _G:.2g} m/s^2 at hover)")
        out[axis] = {"fit": mode == "fit" or not why, "value": val, "stderr": s, "rho_bias": worst[1],
                     "reason": why or "fitted"}
    return out
