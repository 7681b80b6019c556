"""Monte-Carlo validation of the quantisation-noise theory.

A wheel angle is generated, quantised at R bits (theta_q = q round(theta / q)), and
both theta_q and theta are run through the discrete filters of the estimator (two
(25)-type stages, the second with time constant tau (``direct``) or 1/K_we
(``momentum``)); the noise is the difference of the two outputs (the filters are
linear, so it is the filtered quantisation error, transient included, and the
filter lag on the true signal cancels).  After ``n_burn`` samples the mean squares
are accumulated.  Everything is a ``lax.scan`` over time, vmapped over episodes and
over configurations (R, tau, T_s, motion are arrays: a sweep never recompiles).

Wheel motion (``WheelMotion``, all in counts of the encoder, so whiteness depends on
it alone): per-episode mean speed c (1 + spread (u - 1/2)) counts/sample, a
sinusoidal speed modulation of relative depth ``mod_depth`` and frequency
``mod_freq`` [Hz] with random phase, and optionally an iid per-sample increment
``jitter * U[0, 1)`` counts.  ``jitter = 1`` makes the quantisation error *exactly*
iid uniform (given the past, the fractional count is uniform): the white-noise
premise of (23) holds by construction, and the theory must match to within the
sampling error.  ``jitter = 0`` is a smooth wheel: the error is a deterministic
sawtooth and the premise fails when the wheel moves few counts per sample.

The sampling error of the estimate is derived, not guessed: for a linear filter h
driven by iid noise of variance V and fourth cumulant k4 (= -1.2 V^2 for a uniform
error), y = h * xi has

    Cov(y_0^2, y_m^2) = 2 C(m)^2 + k4 sum_j h_j^2 h_{j+m}^2,   C(m) = V sum_j h_j h_{j+m},

and the mean of N consecutive y^2 has variance (1/N) sum_{|m|<N} (1 - |m|/N) Cov(m)
(``mc_standard_error``).  The effective sample size 2 sigma^4 / Var counts how many
independent Gaussian samples would give the same precision.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cio_jax.errors import ConfigError
from cio_jax.quantization._lyapunov import LTISystem, impulse_response, noise_gain, series
from cio_jax.quantization._theory import (
    ESTIMATORS,
    FORMS,
    _check_choice,
    _f,
    pseudo_differentiator,
    quantization_step,
    quantization_variance,
)

UNIFORM_EXCESS_KURTOSIS = -1.2
"""k4 / V^2 of a uniform distribution."""


class WheelMotion(NamedTuple):
    """Wheel angle model, in encoder counts (arrays; broadcast against R, tau, T_s)."""

    counts_per_sample: jnp.ndarray  # mean wheel travel per sample [counts]
    spread: jnp.ndarray             # per-episode relative spread of the mean speed
    mod_depth: jnp.ndarray          # relative depth of the sinusoidal speed modulation
    mod_freq: jnp.ndarray           # its frequency [Hz]
    jitter: jnp.ndarray             # width of iid per-sample increments U[0, jitter) [counts]


def white_motion(counts_per_sample=10.0) -> WheelMotion:
    """A wheel whose quantisation error is exactly iid uniform (jitter = 1 count).

    Args:
        counts_per_sample: mean wheel travel per sample [counts].

    Returns:
        The ``WheelMotion``.
    """
    return WheelMotion(_f(counts_per_sample), _f(0.0), _f(0.0), _f(1.0), _f(1.0))


def smooth_motion(counts_per_sample, mod_depth=0.2, mod_freq=1.0, spread=0.0) -> WheelMotion:
    """A smoothly moving wheel: mean speed plus a sinusoidal speed modulation, no
    jitter.  This is where the white-noise premise can fail.

    Args:
        counts_per_sample: mean wheel travel per sample [counts].
        mod_depth: relative depth of the sinusoidal speed modulation.
        mod_freq: modulation frequency [Hz].
        spread: per-episode spread of the mean speed (relative).

    Returns:
        The ``WheelMotion``.
    """
    return WheelMotion(_f(counts_per_sample), _f(spread), _f(mod_depth), _f(mod_freq), _f(0.0))


def counts_per_sample(speed, bits, ts):
    """Wheel travel per sample [counts] at wheel rate ``speed`` [rad/s].

    Args:
        speed: wheel rate [rad/s].
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        ts: sampling period T_s [s].

    Returns:
        Counts per sample.
    """
    return jnp.abs(_f(speed)) * _f(ts) / quantization_step(bits)


class MCResult(NamedTuple):
    """Per-episode mean squares after burn-in (the noise has zero mean)."""

    error_var: jnp.ndarray      # quantisation error xi [rad^2]   (theory: q^2/12)
    error_lag1: jnp.ndarray     # mean xi[k] xi[k-1] / (q^2/12): 0 for a white error
    velocity_var: jnp.ndarray   # first stage (wheel rate) [rad^2/s^2]
    torque_var: jnp.ndarray     # torque estimate [N^2 m^2]
    torque_peak: jnp.ndarray    # max |torque noise| after burn-in [N m]
    torque_exceed: jnp.ndarray  # fraction of samples with |torque noise| > 3 sigma(exact theory)


def _episode(key, bits, t1, t2, ts, inertia, motion: WheelMotion, n_steps: int, n_burn: int,
             form: str):
    q = quantization_step(bits)
    k_phase, k_psi, k_speed, k_jit = jax.random.split(key, 4)
    phi = jax.random.uniform(k_phase, dtype=q.dtype)
    psi = 2.0 * jnp.pi * jax.random.uniform(k_psi, dtype=q.dtype)
    c = motion.counts_per_sample * (1.0 + motion.spread * (jax.random.uniform(k_speed, dtype=q.dtype) - 0.5))
    w = 2.0 * jnp.pi * motion.mod_freq * ts                      # modulation [rad/sample]
    w_safe = jnp.where(w > 0, w, 1.0)
    a1, a2 = jnp.exp(-ts / t1), jnp.exp(-ts / t2)
    V = quantization_variance(bits)
    # 3 sigma of the exact (Lyapunov) theory, in units of the second stage's output
    thr = 3.0 * jnp.sqrt(V * noise_gain(series(pseudo_differentiator(t1, ts, form),
                                                pseudo_differentiator(t2, ts, form))))
    # output scaling of the unit-ramp-gain form, (1 - a) tau / T_s (1 for the paper's form)
    k1 = 1.0 if form == "paper" else -jnp.expm1(-ts / t1) * t1 / ts
    k2 = 1.0 if form == "paper" else -jnp.expm1(-ts / t2) * t2 / ts

    def angle_counts(k, walk):
        kf = k.astype(q.dtype)
        mod = jnp.where(w > 0, (jnp.cos(psi) - jnp.cos(w * kf + psi)) / w_safe, kf * jnp.sin(psi))
        return phi + c * kf + c * motion.mod_depth * mod + walk

    theta0 = q * angle_counts(jnp.asarray(0), jnp.zeros((), q.dtype))
    zero = jnp.zeros((), q.dtype)

    def step(carry, k):
        x1, x2, walk, xi_prev, s_xi, s_lag, s_v, s_t, peak, n_ex = carry
        theta = q * angle_counts(k, walk)
        theta_q = q * jnp.round(theta / q)
        u = jnp.stack([theta_q, theta])                          # (2,) channels
        e1 = k1 * (u - x1) / t1                                  # (25b), stage 1
        e2 = k2 * (e1 - x2) / t2                                 # (25b), stage 2
        x1n = a1 * x1 + (1.0 - a1) * u                           # (25a)
        x2n = a2 * x2 + (1.0 - a2) * e1
        xi = theta_q - theta
        v, acc = e1[0] - e1[1], e2[0] - e2[1]
        m = (k >= n_burn).astype(q.dtype)
        walk_n = walk + motion.jitter * jax.random.uniform(jax.random.fold_in(k_jit, k), dtype=q.dtype)
        carry = (x1n, x2n, walk_n, xi, s_xi + m * xi * xi, s_lag + m * xi * xi_prev,
                 s_v + m * v * v, s_t + m * acc * acc,
                 jnp.maximum(peak, m * jnp.abs(acc)), n_ex + m * (jnp.abs(acc) > thr))
        return carry, None

    init = (jnp.full((2,), theta0), jnp.zeros((2,), q.dtype)) + (zero,) * 8
    carry, _ = lax.scan(step, init, jnp.arange(n_steps + n_burn))
    _, _, _, _, s_xi, s_lag, s_v, s_t, peak, n_ex = carry
    n = float(n_steps)
    return MCResult(s_xi / n, s_lag / n / V, s_v / n, inertia**2 * s_t / n,
                    jnp.abs(inertia) * peak, n_ex / n)


def monte_carlo_cascade(key, bits, t1, t2, ts, motion: WheelMotion, *, inertia=1.0,
                        n_episodes: int = 16, n_steps: int = 4000, n_burn: int = 1000,
                        form: str = "paper") -> MCResult:
    """Monte Carlo of a 2-stage cascade of (25) stages with time constants (t1, t2):
    ``direct`` is t2 = tau, ``momentum`` is t2 = 1/K_we.  All of bits, t1, t2, ts,
    inertia and the motion fields are arrays broadcast together (one compilation
    for any mix of estimators); returns per-episode mean squares of shape
    broadcast(...) + (n_episodes,).

    ``form``: ``"paper"`` runs (25a, 25b) as printed, ``"unit"`` the unit-ramp-gain
    variant (outputs scaled by (1 - a) t / T_s, see ``_theory``).

    Not jitted (library rule): jit it at the call site with ``n_episodes``,
    ``n_steps``, ``n_burn``, ``form`` static.  Choose ``n_burn`` of at least ~30 max(t1, t2)/T_s
    so the start-up transient is negligible.

    Args:
        key: PRNG key.
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        t1: time constant of the first stage [s].
        t2: time constant of the second stage [s] (1/K_we for the momentum observer).
        ts: sampling period T_s [s].
        motion: the wheel motion (``WheelMotion``, in counts).
        inertia: wheel spin inertia J [kg m^2].
        n_episodes: independent episodes (static).
        n_steps: samples per episode after burn-in (static).
        n_burn: burn-in samples (static); at least ~30 max(t1, t2)/T_s.
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The ``MCResult``: per-episode mean squares, shape broadcast(...) + (n_episodes,).
    """
    _check_choice("form", form, FORMS)
    args = (_f(bits), _f(t1), _f(t2), _f(ts), _f(inertia)) + tuple(_f(m) for m in motion)
    shape = jnp.broadcast_shapes(*(x.shape for x in args))
    flat = [jnp.broadcast_to(x, shape).reshape(-1) for x in args]
    n_cfg = flat[0].shape[0]
    keys = jax.random.split(key, n_cfg * n_episodes).reshape(n_cfg, n_episodes, -1)

    def one_config(keys_c, b, t1_, t2_, ts_, J, *mot):
        mot = WheelMotion(*mot)
        run = jax.vmap(lambda k: _episode(k, b, t1_, t2_, ts_, J, mot, n_steps, n_burn, form))
        return run(keys_c)

    out = jax.vmap(one_config)(keys, *flat)
    return MCResult(*(x.reshape(shape + (n_episodes,)) for x in out))


def monte_carlo(key, bits, tau, ts, motion: WheelMotion, *, inertia=1.0,
                estimator: str = "direct", gain=None, n_episodes: int = 16,
                n_steps: int = 4000, n_burn: int = 1000, form: str = "paper") -> MCResult:
    """Quantise and filter through the ``estimator``'s discrete filters (see
    ``monte_carlo_cascade``; jit with ``estimator`` static as well).

    Args:
        key: PRNG key.
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        motion: the wheel motion (``WheelMotion``, in counts).
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        n_episodes: independent episodes (static).
        n_steps: samples per episode after burn-in (static).
        n_burn: burn-in samples (static); at least ~30 max(t1, t2)/T_s.
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The ``MCResult``.

    Raises:
        ConfigError: an input out of range or an unknown choice (names it).
    """
    _check_choice("estimator", estimator, ESTIMATORS)
    if estimator == "direct":
        t2 = _f(tau)
    else:
        if gain is None:
            raise ConfigError("the momentum estimator needs K_we [1/s], got None", field="gain")
        t2 = 1.0 / _f(gain)
    return monte_carlo_cascade(key, bits, tau, t2, ts, motion, inertia=inertia,
                               n_episodes=n_episodes, n_steps=n_steps, n_burn=n_burn, form=form)


def mc_standard_error(sys: LTISystem, V, n_steps: int, n_episodes: int,
                      excess_kurtosis=UNIFORM_EXCESS_KURTOSIS, length: int = 2048):
    """Standard deviation of the Monte-Carlo variance estimate (the mean of y^2 over
    ``n_steps`` consecutive stationary samples in each of ``n_episodes`` independent
    episodes) for a filter ``sys`` driven by iid noise of variance V; and the
    effective sample size.  ``length`` (static) truncates the impulse response:
    take it several times the filter's memory, and <= n_steps.

    Args:
        sys: the discrete system (``LTISystem``).
        V: variance of the white input.
        n_steps: samples per episode after burn-in (static).
        n_episodes: independent episodes (static).
        excess_kurtosis: excess kurtosis of the input noise (uniform: -1.2).
        length: impulse-response length (static).

    Returns:
        ``(std, effective_samples)``: the standard deviation of the variance estimate and the effective sample size.
    """
    V = _f(V)
    h = impulse_response(sys, length)
    C = V * jnp.correlate(h, h, mode="full")                     # lags -(L-1)..(L-1)
    D = jnp.correlate(h * h, h * h, mode="full")
    lags = jnp.arange(-(length - 1), length).astype(V.dtype)
    w = jnp.clip(1.0 - jnp.abs(lags) / n_steps, 0.0, None)
    cov = 2.0 * C**2 + excess_kurtosis * V**2 * D
    var = jnp.sum(w * cov) / (n_steps * n_episodes)
    sigma2 = C[length - 1]
    return jnp.sqrt(var), 2.0 * sigma2**2 / var


__all__ = [
    "UNIFORM_EXCESS_KURTOSIS",
    "WheelMotion",
    "white_motion",
    "smooth_motion",
    "counts_per_sample",
    "MCResult",
    "monte_carlo",
    "monte_carlo_cascade",
    "mc_standard_error",
]
