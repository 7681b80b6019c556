"""Exact zero-order-hold building blocks shared by all observers.

Every observer (docs/observers.md) reduces to the first-order filter

    y' = K (u - y)                                   (continuous)
    y[k] = a y[k-1] + (1 - a) u[k],   a = exp(-K T_s)   (exact ZOH)

where ``u[k]`` is held constant over the interval (t[k-1], t[k]] that ends at the
sample it was measured at (no delay: the estimate at t[k] uses the sample at t[k]).
With a constant input the error decays as a^k = exp(-K t): the time constant is 1/K
exactly, whatever T_s.

Momentum observers ``r = K [p(t) - p(0) - int (u + r) dt]`` satisfy r' = K (p' - u - r).
Over one interval p' is not known pointwise, but its interval mean is exactly
(p[k] - p[k-1]) / T_s, so the exact discretisation with the held input is

    r[k] = a r[k-1] + (1 - a) ((p[k] - p[k-1]) / T_s - u[k]).

Pseudo-differentiator s / (1 + tau s) on an angle xi.  Two forms (static flag):

* ``"unit"`` (default): the ZOH-exact low-pass 1/(1+tau s) of the interval-mean
  rate (xi[k] - xi[k-1]) / T_s:  y[k] = a y[k-1] + (1 - a)/T_s * dxi[k].
  A ramp of slope w gives exactly w in steady state.
* ``"paper"``: the paper's (25a, 25b), x[k+1] = a x[k] + (1-a) xi[k],
  e[k] = (xi[k] - x[k]) / tau.  Written on d = xi - x this is
  y[k] = a y[k-1] + dxi[k] / tau: the same pole, but a ramp of slope w gives
  w T_s / (tau (1 - a)) (1.0508 w at T_s = 10 ms, tau = 100 ms: 5 % high).

Both are written on increments dxi, never on the raw angle, so float32 keeps full
resolution however many turns the wheel has made.
"""

from __future__ import annotations

import jax.numpy as jnp

PD_FORMS = ("unit", "paper")


def zoh_pole(gain, dt):
    """a = exp(-K T_s), the discrete pole of y' = K (u - y) sampled with a ZOH.

    Args:
        gain: K [1/s].
        dt: T_s [s].

    Returns:
        a.
    """
    return jnp.exp(-gain * dt)


def lowpass(y_prev, u, a):
    """One exact-ZOH step of y' = K (u - y) with pole ``a``.

    Args:
        y_prev: y[k-1].
        u: u[k], held over the interval.
        a: the pole (``zoh_pole``).

    Returns:
        y[k].
    """
    return a * y_prev + (1.0 - a) * u


def pd_gain(tau, dt, form: str):
    """(a, c) of the pseudo-differentiator y[k] = a y[k-1] + c dxi[k].

    Args:
        tau: its time constant [s].
        dt: T_s [s].
        form: ``"unit"`` (c = (1 - a) / T_s) or ``"paper"`` (c = 1 / tau).

    Returns:
        (a, c).
    """
    if form not in PD_FORMS:
        raise ValueError(f"pd_form: expected one of {PD_FORMS}, got {form!r}")
    a = jnp.exp(-dt / tau)
    c = (1.0 - a) / dt if form == "unit" else 1.0 / tau
    return a, c


def pseudo_diff(y_prev, dxi, a, c):
    """One step of the pseudo-differentiator on the increment ``dxi``.

    Args:
        y_prev: y[k-1].
        dxi: the increment over the interval.
        a: pole (``pd_gain``).
        c: input gain (``pd_gain``).

    Returns:
        y[k].
    """
    return a * y_prev + c * dxi


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm with a finite (zero) gradient at x = 0.

    Args:
        x: the array.
        axis: the axis reduced.
        keepdims: keep it with length 1.

    Returns:
        |x|.
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_sqrt(x):
    """sqrt(x) for x > 0, else 0, with a finite gradient everywhere.

    Args:
        x: the array.

    Returns:
        sqrt(max(x, 0)).
    """
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_unit(x, axis=-1, eps=1e-9):
    """x / |x| along ``axis``, zero where |x| <= eps (never NaN).

    Args:
        x: the array.
        axis: the axis of the vectors.
        eps: below this norm the result is zero.

    Returns:
        The unit vectors.
    """
    n = safe_norm(x, axis=axis, keepdims=True)
    big = n > eps
    return jnp.where(big, x / jnp.where(big, n, 1.0), 0.0)
