"""Estimator scoring: RMSE, drift, NEES/NIS and their chi-square bounds.

Array functions are plain ``jax.numpy`` (jit/vmap-able, any float dtype); the
chi-square bounds are static numbers computed with scipy.

NEES ε_k = e_kᵀ P_k⁻¹ e_k with e = x̂ − x (angles wrapped); NIS = yᵀ S⁻¹ y (the
EKF reports it per update).  For N independent runs the average of N values with
n degrees of freedom lies, for a consistent filter, within
``chi2_bounds(n, N, alpha)`` = [χ²_{α/2}(N n)/N, χ²_{1−α/2}(N n)/N] with
probability 1 − α at each time step (Bar-Shalom, Li, Kirubarajan §5.4).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def rmse(err, axis=None, where=None):
    """sqrt(mean(‖e‖²)) over the last axis (vector norm) then ``axis``.

    ``where`` (broadcastable to err.shape[:-1]) selects samples; NaN if none."""
    sq = jnp.sum(jnp.square(err), axis=-1)
    if where is None:
        return jnp.sqrt(jnp.mean(sq, axis=axis))
    w = jnp.broadcast_to(where, sq.shape).astype(sq.dtype)
    return jnp.sqrt(jnp.sum(sq * w, axis=axis) / jnp.sum(w, axis=axis))


def rms_over_time(err):
    """(E, T, d) errors → (T,) RMS of ‖e‖ across episodes: the drift curve."""
    return jnp.sqrt(jnp.mean(jnp.sum(jnp.square(err), axis=-1), axis=0))


def nees(err, P):
    """eᵀ P⁻¹ e for e (..., n) and P (..., n, n) (Cholesky solve)."""
    L = jnp.linalg.cholesky(P)
    z = jnp.linalg.solve(L, err[..., None])[..., 0]
    return jnp.sum(jnp.square(z), axis=-1)


def chi2_bounds(dof: int, n_runs: int = 1, alpha: float = 0.05) -> tuple[float, float]:
    """Two-sided (1 − alpha) bounds for the average of ``n_runs`` χ²(dof) values."""
    from scipy.stats import chi2

    n = dof * n_runs
    return float(chi2.ppf(alpha / 2, n) / n_runs), float(chi2.ppf(1 - alpha / 2, n) / n_runs)


def fraction_inside(values, lo: float, hi: float):
    """Fraction of finite ``values`` within [lo, hi]."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.mean((v >= lo) & (v <= hi))) if v.size else float("nan")


def average_nis(nis, dof, used):
    """Per time step mean NIS over episodes where the update was used, and the
    common dof (``dof`` must be the same wherever used).  nis/dof/used (E, T)."""
    used = jnp.asarray(used, bool)
    cnt = jnp.sum(used, axis=0)
    mean = jnp.sum(jnp.where(used, nis, 0.0), axis=0) / jnp.maximum(cnt, 1)
    return jnp.where(cnt > 0, mean, jnp.nan), cnt
