"""What is tuned and how: the names of the EKF's tunable covariances, their
unconstrained parameterisation θ (log-diagonal or per-3×3-block Cholesky; every
covariance positive definite by construction), held entries, the common covariance
scale, and the starting values from ``cio noise``.  See docs/tuning.md."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import EkfParams
from cio_jax.tuning.data import TuningError

TUNABLE = ("Q", "R_gyro", "R_accel", "R_attitude", "R_contact", "var_normal", "P0")
FORMS = ("diag", "chol")


class TuneSpace(NamedTuple):
    """What is tuned (static): names from ``TUNABLE``; ``q_form`` / ``r_form``
    ``"diag"`` (log-diagonal) or ``"chol"`` (Cholesky per 3×3 block)."""

    tune: tuple[str, ...] = ("Q", "R_gyro", "R_accel")
    q_form: str = "diag"
    r_form: str = "diag"


def check_spec(spec: TuneSpace) -> TuneSpace:
    """``spec`` with its names and forms checked.

    Args:
        spec: the ``TuneSpace``.

    Returns:
        The ``TuneSpace`` with duplicates dropped.

    Raises:
        TuningError: an unknown name or form (field ``tune``, ``q_form``, ``r_form``).
    """
    tune = tuple(spec.tune)
    bad = [t for t in tune if t not in TUNABLE]
    if bad or not tune:
        raise TuningError(f"expected a comma-separated subset of {', '.join(TUNABLE)}, got "
                          f"{','.join(tune) or '(nothing)'}", field="tune")
    for name in ("q_form", "r_form"):
        if getattr(spec, name) not in FORMS:
            raise TuningError(f"expected one of {FORMS}, got {getattr(spec, name)!r}", field=name)
    return TuneSpace(tuple(dict.fromkeys(tune)), spec.q_form, spec.r_form)


_TRIL3 = np.tril_indices(3)


def _chol_block_theta(M):
    L = jnp.linalg.cholesky(M)
    L = L.at[jnp.diag_indices(3)].set(jnp.log(jnp.diagonal(L)))
    return L[_TRIL3]


def _chol_block(t):
    L = jnp.zeros((3, 3), t.dtype).at[_TRIL3].set(t)
    L = L.at[jnp.diag_indices(3)].set(jnp.exp(jnp.diagonal(L)))
    return L @ L.T


def init_theta(spec: TuneSpace, params: EkfParams, P0=None) -> dict:
    """θ for the starting ``params`` (and ``P0`` (15, 15) when it is tuned).
    Off-diagonal terms are dropped in the ``diag`` forms.

    Args:
        spec: what is tuned.
        params: the starting ``EkfParams``.
        P0: the starting P0 (15, 15) when "P0" is tuned.

    Returns:
        θ, name → array.

    Raises:
        TuningError: a starting value that is not positive definite, or P0 missing.
    """
    spec = check_spec(spec)
    th = {}
    for name in spec.tune:
        if name == "P0":
            if P0 is None:
                raise TuningError("tuning it needs a starting P0 (15, 15)", field="P0")
            th[name] = jnp.log(jnp.diagonal(jnp.asarray(P0)))
        elif name == "var_normal":
            th[name] = jnp.log(jnp.asarray(params.var_normal))
        else:
            M = jnp.asarray(getattr(params, name))
            form = spec.q_form if name == "Q" else spec.r_form
            if form == "diag":
                th[name] = jnp.log(jnp.diagonal(M))
            else:
                nb = M.shape[0] // 3
                th[name] = jnp.stack([_chol_block_theta(M[3 * b:3 * b + 3, 3 * b:3 * b + 3]) for b in range(nb)])
    for k, v in th.items():
        if not bool(jnp.all(jnp.isfinite(v))):
            raise TuningError("the starting value must be positive definite with finite entries", field=k)
    return th


def apply_theta(spec: TuneSpace, theta: dict, params: EkfParams, P0=None):
    """(params, P0) with the tuned entries of θ substituted (P0 returned as given
    unless "P0" is tuned, then (15, 15)).

    Args:
        spec: what is tuned.
        theta: θ, name → array.
        params: the ``EkfParams`` to update.
        P0: returned as given unless "P0" is tuned.

    Returns:
        ``(EkfParams, P0)``.
    """
    upd = {}
    for name, t in theta.items():
        if name == "P0":
            P0 = jnp.diag(jnp.exp(t))
        elif name == "var_normal":
            upd[name] = jnp.exp(t)
        else:
            form = spec.q_form if name == "Q" else spec.r_form
            if form == "diag":
                upd[name] = jnp.diag(jnp.exp(t))
            else:
                blocks = [_chol_block(t[b]) for b in range(t.shape[0])]
                upd[name] = jax.scipy.linalg.block_diag(*blocks)
    return params._replace(**upd), P0


def hold_mask(theta: dict, hold: dict | None) -> dict:
    """``hold`` as booleans of θ's shapes (all False when None: the optimiser step is
    compiled for one structure whether or not anything is held).

    Args:
        theta: θ.
        hold: name → booleans (broadcast to the entry's shape), or None.

    Returns:
        name → boolean array of θ's shapes.

    Raises:
        TuningError: a held name that is not tuned (field ``hold``).
    """
    hold = hold or {}
    extra = sorted(set(hold) - set(theta))
    if extra:
        raise TuningError(f"{', '.join(extra)} not tuned (expected names of {', '.join(theta)})", field="hold")
    return {k: jnp.array(jnp.broadcast_to(jnp.asarray(hold.get(k, False), bool), jnp.shape(v)))
            for k, v in theta.items()}



#: covariance fields of EkfParams scaled together by ``scale_covariances``
COVARIANCE_FIELDS = ("Q", "R_gyro", "R_accel", "R_attitude", "R_contact", "var_normal", "var_wheel", "R_ground")


def scale_covariances(params: EkfParams, c) -> EkfParams:
    """Every covariance of ``params`` (Q and all measurement noises) times ``c``.
    The EKF's estimate is blind to this (K = P⁻Hᵀ(HP⁻Hᵀ + R)⁻¹ and P⁻ = FPFᵀ + dt Q are
    unchanged in x when P0, Q and every R scale together; tested): only the reported
    covariance scales, by ``c``, and with it NEES and NIS by 1/``c``.  Gates in sigmas
    would see the change; the default gates are off (``inf``).

    Args:
        params: the ``EkfParams``.
        c: the scale.

    Returns:
        The scaled ``EkfParams``.
    """
    c = jnp.asarray(c)
    return params._replace(**{k: getattr(params, k) * c for k in COVARIANCE_FIELDS
                              if getattr(params, k) is not None})


def consistency_scale(metrics: dict) -> float:
    """The ``c`` for ``scale_covariances`` that makes the average NEES equal its
    degrees of freedom on the data ``metrics`` came from (``metrics_from_terms``;
    without truth, the average NIS per degree of freedom equal 1).

    Args:
        metrics: ``metrics_from_terms``' dict.

    Returns:
        c.
    """
    a, n = metrics.get("anees"), metrics.get("anees_dof") or 0
    if a is not None and n and np.isfinite(a):
        return float(a) / n
    return float(metrics["nis_per_dof"])


def params_from_noise(noise: dict, base: EkfParams) -> EkfParams:
    """Apply ``cio noise``'s JSON (``noise["ekf"]``: ``R_gyro``, ``R_accel`` as
    3-vectors of variances, optional ``Q_rate``/``Q_accel`` 3-vectors for the
    rate and acceleration states) to ``base``.  R_gyro and R_accel are replaced (the
    sensor's measured white noise); the Q entries are *lower bounds* (the bias wander a
    motionless IMU shows; the vehicle's motion needs more), so each diagonal entry is
    raised to its bound where ``base`` is below it and kept otherwise (the bounds alone
    start Q 4-6 orders of magnitude below what a flight needs).

    Args:
        noise: ``cio noise``'s JSON document.
        base: the ``EkfParams`` to update.

    Returns:
        The updated ``EkfParams``.

    Raises:
        TuningError: not that document, or a bad entry (field ``init``).
    """
    ekf = noise.get("ekf") if isinstance(noise, dict) else None
    if not isinstance(ekf, dict):
        raise TuningError("expected the JSON of `cio noise` (an object with key 'ekf')", field="init")
    dtype = base.Q.dtype
    upd = {}
    for key in ("R_gyro", "R_accel"):
        if key in ekf and ekf[key] is not None:
            v = np.asarray(ekf[key], float)
            if v.shape != (3,) or not np.all(np.isfinite(v) & (v > 0)):
                raise TuningError(f"ekf.{key}: expected 3 positive variances, got {ekf[key]!r}", field="init")
            upd[key] = jnp.diag(jnp.asarray(v, dtype))
    Q = np.array(base.Q, float)
    for key, sl in (("Q_rate", slice(9, 12)), ("Q_accel", slice(12, 15))):
        if ekf.get(key) is not None:
            v = np.asarray(ekf[key], float)
            if v.shape != (3,) or not np.all(np.isfinite(v) & (v > 0)):
                raise TuningError(f"ekf.{key}: expected 3 positive rates, got {ekf[key]!r}", field="init")
            idx = np.arange(sl.start, sl.stop)
            Q[idx, idx] = np.maximum(Q[idx, idx], v)
    upd["Q"] = jnp.asarray(Q, dtype)
    return base._replace(**upd)

