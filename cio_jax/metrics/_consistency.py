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
    """Root-mean-square error norm: sqrt(mean(‖e‖²)), the norm over the last axis.

    Args:
        err: errors (..., d).
        axis: the axes of ``err.shape[:-1]`` to average over (None: all).
        where: optional mask broadcastable to ``err.shape[:-1]`` selecting samples.

    Returns:
        The RMSE (a scalar, or the axes not averaged); NaN where no sample is selected.
    """
    sq = jnp.sum(jnp.square(err), axis=-1)
    if where is None:
        return jnp.sqrt(jnp.mean(sq, axis=axis))
    w = jnp.broadcast_to(where, sq.shape).astype(sq.dtype)
    return jnp.sqrt(jnp.sum(sq * w, axis=axis) / jnp.sum(w, axis=axis))


def rms_over_time(err):
    """The drift curve: the RMS of ‖e‖ across episodes at each time step.

    Args:
        err: errors (E, T, d).

    Returns:
        (T,) RMS error norm over the E episodes.
    """
    return jnp.sqrt(jnp.mean(jnp.sum(jnp.square(err), axis=-1), axis=0))


def nees(err, P):
    """Normalised estimation error squared, eᵀ P⁻¹ e (by a Cholesky solve).

    Args:
        err: errors (..., n).
        P: covariances (..., n, n), positive definite.

    Returns:
        (...,) NEES values.
    """
    L = jnp.linalg.cholesky(P)
    z = jnp.linalg.solve(L, err[..., None])[..., 0]
    return jnp.sum(jnp.square(z), axis=-1)


def chi2_bounds(dof: int, n_runs: int = 1, alpha: float = 0.05) -> tuple[float, float]:
    """Two-sided (1 − alpha) bounds for the average of ``n_runs`` χ²(dof) values.

    Args:
        dof: degrees of freedom of one value (3 for a velocity NEES).
        n_runs: how many independent values are averaged.
        alpha: the two-sided significance level.

    Returns:
        (lower, upper) bounds of the average.
    """
    from scipy.stats import chi2

    n = dof * n_runs
    return float(chi2.ppf(alpha / 2, n) / n_runs), float(chi2.ppf(1 - alpha / 2, n) / n_runs)


def fraction_inside(values, lo: float, hi: float):
    """Fraction of the finite ``values`` within [lo, hi].

    Args:
        values: numbers (any shape); non-finite ones are left out.
        lo: lower bound.
        hi: upper bound.

    Returns:
        The fraction in [0, 1], or NaN when no value is finite.
    """
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.mean((v >= lo) & (v <= hi))) if v.size else float("nan")


def average_nis(nis, dof, used):
    """Per time step mean NIS over the episodes where the update was used.

    Args:
        nis: normalised innovations squared (E, T).
        dof: the update's degrees of freedom (E, T); the same wherever it is used.
        used: whether the update was applied (E, T).

    Returns:
        (mean (T,), NaN where no episode used it; count (T,) of the episodes that did).
    """
    used = jnp.asarray(used, bool)
    cnt = jnp.sum(used, axis=0)
    mean = jnp.sum(jnp.where(used, nis, 0.0), axis=0) / jnp.maximum(cnt, 1)
    return jnp.where(cnt > 0, mean, jnp.nan), cnt
