"""Drag fit, a constant horizontal wind per episode (``DragOptions.wind``).

The rotor drag is linear in the air velocity v_air = v - R^T w (w the wind in the world
frame, horizontal): k_r F_r(v - R^T w) = k_r F_r(v) - k_r F_0(R^T w), with F_0 the rotor
feature without the hub rates.  So the rows stay linear in (k_r, c = k_r w): the wind is
c / k_r (errors by the delta method).  The body drag sees v_air through |v_air| v_air:
the fit is repeated ``WIND_ITER`` times with the body columns at the last wind estimate.
A wind is separable from the accelerometer bias only where the yaw turns (R^T w then
rotates in the body frame): the identifiability rule decides, as for the other terms.
"""

from __future__ import annotations

import numpy as np

from cio_jax.model import rotor_drag

WIND_ITER = 2


def wind_columns(p1, n: np.ndarray, R: np.ndarray, m: float) -> tuple[list, list]:
    """Columns (E, T, 2) of k_r w_x and k_r w_y per episode, and their names.

    Args:
        p1: vehicle parameters with k_r = 1.
        n: rotor speeds (E, T, R) [rev/s].
        R: world-from-body rotations (E, T, 3, 3).
        m: total mass [kg].

    Returns:
        ``(columns, names)``.
    """
    E = n.shape[0]
    cols, names = [], []
    for k, axis in enumerate("xy"):
        u = R[..., k, :]                                       # R^T e_k in the body frame
        f0 = np.asarray(rotor_drag(p1, n, u, None))[..., :2] / m
        for e in range(E):
            c = np.zeros_like(f0)
            c[e] = -f0[e]
            cols.append(c)
            names.append(f"wind_{axis}" + (f"[{e}]" if E > 1 else ""))
    return cols, names


def _index(names, axis: str, e: int, E: int) -> int:
    return names.index(f"wind_{axis}" + (f"[{e}]" if E > 1 else ""))


def wind_estimate(theta: np.ndarray, names, E: int) -> np.ndarray:
    """The wind (E, 2) [m/s] of a fit: c / k_r (0 where k_r is 0)."""
    k = theta[0]
    w = np.array([[theta[_index(names, a, e, E)] for a in "xy"] for e in range(E)])
    return w / k if k != 0 else np.zeros_like(w)


def wind_result(theta: np.ndarray, covs, names, active, E: int) -> list[dict]:
    """Per episode: the wind [m/s] and its standard error (the larger over ``covs``)."""
    out = []
    k = theta[0]
    for e in range(E):
        val, se = [], []
        for a in "xy":
            j = _index(names, a, e, E)
            c = theta[j]
            w = c / k if k != 0 else float("nan")
            g = np.array([-c / k**2, 1.0 / k]) if k != 0 else np.array([np.nan, np.nan])
            ia, ja = active.index(0), active.index(j)
            var = [float(g @ C[np.ix_([ia, ja], [ia, ja])] @ g) for C in covs]
            val.append(float(w))
            se.append(float(np.sqrt(max(max(var), 0.0))))
        out.append({"episode": e, "value_m_s": val, "stderr_m_s": se})
    return out
