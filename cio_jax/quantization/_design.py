"""Beyond the paper: sensitivities of the noise floor, and the time constants that
minimise the required encoder resolution under a bandwidth constraint.

Sensitivities are ``jax.grad`` of the exact (Lyapunov) noise floor with respect to
tau and T_s.

Design problem.  The estimators are 2-stage cascades with time constants (t1, t2):
(tau, tau) for the direct double pseudo-differentiator, (tau, 1/K_we) for the
momentum observer (5c).  The paper requires the filter to be "faster than 100 ms".
We state that as a bandwidth constraint on the estimator's low-pass part
1 / ((1 + t1 s)(1 + t2 s)) (the continuous prototype of (25)): its -3 dB frequency
must be at least w_b, i.e.

    (1 + t1^2 w_b^2)(1 + t2^2 w_b^2) <= 2.

The required bits fall monotonically in each time constant (more smoothing, less
noise), so the constraint is active; parametrised by x = t1^2 w_b^2 in (0, 1),
t2^2 w_b^2 = (1 - x)/(1 + x), the problem is one-dimensional.  It is solved by a
grid search refined with Newton steps on dR/dx (``jax.grad``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cio_jax.quantization._lyapunov import noise_gain, series
from cio_jax.quantization._theory import (
    TWO_PI,
    _check_positive,
    _f,
    estimator_system,
    pseudo_differentiator,
    quantization_variance,
)


class NoiseSensitivity(NamedTuple):
    """The exact torque noise floor at ``bits`` and the required bits for ``signal``,
    each with its gradients in tau and T_s (units with each field)."""
    sigma: jnp.ndarray          # torque noise floor [N m] at ``bits``
    dsigma_dtau: jnp.ndarray    # [N m / s]
    dsigma_dts: jnp.ndarray     # [N m / s]
    bits: jnp.ndarray           # real-valued required bits for ``signal``
    dbits_dtau: jnp.ndarray     # [bit / s]
    dbits_dts: jnp.ndarray      # [bit / s]


def _sigma(bits, tau, ts, inertia, estimator, gain, form):
    sys = estimator_system(tau, ts, inertia, estimator, gain, form)
    return jnp.sqrt(noise_gain(sys) * quantization_variance(bits))


def _bits(signal, tau, ts, inertia, estimator, gain, form, n_sigma=3.0):
    sys = estimator_system(tau, ts, inertia, estimator, gain, form)
    return jnp.log2(TWO_PI * n_sigma / math.sqrt(12.0) * jnp.sqrt(noise_gain(sys)) / _f(signal))


def noise_sensitivity(bits, signal, tau, ts, inertia, estimator: str = "direct",
                      gain=None, form: str = "paper") -> NoiseSensitivity:
    """Exact noise floor and required bits with their gradients in tau and T_s.

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        signal: detection signal S [N m].
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The ``NoiseSensitivity`` (sigma at ``bits``, required bits, and their gradients).
    """
    for name, v in (("bits", bits), ("signal", signal), ("tau", tau), ("ts", ts),
                    ("inertia", inertia)):
        _check_positive(name, v)
    bits, signal, tau, ts = _f(bits), _f(signal), _f(tau), _f(ts)
    s, (ds_dtau, ds_dts) = jax.value_and_grad(_sigma, argnums=(1, 2))(
        bits, tau, ts, inertia, estimator, gain, form)
    r, (dr_dtau, dr_dts) = jax.value_and_grad(_bits, argnums=(1, 2))(
        signal, tau, ts, inertia, estimator, gain, form)
    return NoiseSensitivity(s, ds_dtau, ds_dts, r, dr_dtau, dr_dts)


def cascade_required_bits(signal, t1, t2, ts, inertia, n_sigma=3.0, form: str = "paper"):
    """Exact required bits for a 2-stage cascade of (25) stages with time constants
    (t1, t2) (the momentum observer is t2 = 1/K_we).

    Args:
        signal: detection signal S [N m].
        t1: time constant of the first stage [s].
        t2: time constant of the second stage [s] (1/K_we for the momentum observer).
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        n_sigma: multiple of sigma kept below S.
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        R [bit].
    """
    sys = series(pseudo_differentiator(t1, ts, form), pseudo_differentiator(t2, ts, form))
    G = noise_gain(sys) * _f(inertia) ** 2
    return jnp.log2(TWO_PI * _f(n_sigma) / math.sqrt(12.0) * jnp.sqrt(G) / _f(signal))


def bandwidth(t1, t2):
    """-3 dB frequency [rad/s] of 1/((1 + t1 s)(1 + t2 s)).

    Args:
        t1: time constant of the first stage [s].
        t2: time constant of the second stage [s] (1/K_we for the momentum observer).

    Returns:
        The -3 dB frequency [rad/s].
    """
    t1, t2 = _f(t1), _f(t2)
    s2, p2 = t1**2 + t2**2, (t1 * t2) ** 2
    # (1 + t1^2 w^2)(1 + t2^2 w^2) = 2  ->  p2 w^4 + s2 w^2 - 1 = 0
    w2 = 2.0 / (s2 + jnp.sqrt(s2**2 + 4.0 * p2))
    return jnp.sqrt(w2)


def equal_tau_for_bandwidth(w_b):
    """tau of two equal stages whose cascade has -3 dB frequency w_b:
    sqrt(sqrt(2) - 1) / w_b.

    Args:
        w_b: cascade bandwidth (-3 dB) [rad/s].

    Returns:
        tau [s].
    """
    return math.sqrt(math.sqrt(2.0) - 1.0) / _f(w_b)


class Design(NamedTuple):
    """The optimal stage time constants for a bandwidth, the bits they need, and the
    equal-stage design for comparison (units with each field)."""
    t1: jnp.ndarray              # optimal first time constant [s] (encoder -> rate)
    t2: jnp.ndarray              # optimal second time constant [s] (tau or 1/K_we)
    bits: jnp.ndarray            # required bits at the optimum
    tau_equal: jnp.ndarray       # equal-stage tau meeting the constraint [s]
    bits_equal: jnp.ndarray      # required bits with equal stages
    grad_at_optimum: jnp.ndarray  # dR/dx at the optimum (~0 if interior)


def optimal_time_constants(signal, ts, inertia, w_b, n_grid: int = 2001,
                           newton_steps: int = 8, form: str = "paper") -> Design:
    """Minimise the exact required bits over (t1, t2) subject to
    (1 + t1^2 w_b^2)(1 + t2^2 w_b^2) = 2 (see module docstring).

    Args:
        signal: detection signal S [N m].
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        w_b: cascade bandwidth (-3 dB) [rad/s].
        n_grid: grid points of the search over t1.
        newton_steps: Newton refinements after the grid search.
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The ``Design`` (t1, t2 and the bits they need).
    """
    for name, v in (("signal", signal), ("ts", ts), ("inertia", inertia), ("w_b", w_b)):
        _check_positive(name, v)
    w_b = _f(w_b)

    def t_of(x):
        return jnp.sqrt(x) / w_b, jnp.sqrt((1.0 - x) / (1.0 + x)) / w_b

    def R(x):
        t1, t2 = t_of(x)
        return cascade_required_bits(signal, t1, t2, ts, inertia, form=form)

    xs = jnp.linspace(1e-4, 1.0 - 1e-4, n_grid)
    rs = jax.vmap(R)(xs)
    i = jnp.argmin(rs)
    x = xs[i]
    dR, d2R = jax.grad(R), jax.grad(jax.grad(R))
    lo, hi = xs[jnp.maximum(i - 1, 0)], xs[jnp.minimum(i + 1, n_grid - 1)]

    def newton(_, x):
        h = d2R(x)
        return jnp.clip(x - dR(x) / jnp.where(h > 0, h, 1.0), lo, hi)

    x = lax.fori_loop(0, newton_steps, newton, x)
    t1, t2 = t_of(x)
    te = equal_tau_for_bandwidth(w_b)
    return Design(t1, t2, R(x), te, cascade_required_bits(signal, te, te, ts, inertia, form=form),
                  dR(x))


__all__ = [
    "NoiseSensitivity",
    "noise_sensitivity",
    "cascade_required_bits",
    "bandwidth",
    "equal_tau_for_bandwidth",
    "Design",
    "optimal_time_constants",
]
