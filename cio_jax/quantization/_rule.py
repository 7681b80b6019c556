"""Noise gains and the encoder-resolution rule (paper (10), made exact): the variance
of the wheel-torque estimate per unit quantisation variance, its standard deviation,
and the least resolution R that keeps n_sigma sigma below the detection signal S.
The stages and closed forms they build on are in ``_theory`` (see its docstring for
the two discretisations, ``form="paper"`` and ``form="unit"``)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from cio_jax.quantization._lyapunov import noise_gain, output_variance
from cio_jax.quantization._theory import (
    ESTIMATORS,
    FORMS,
    FORMULAS,
    TWO_PI,
    _check_choice,
    _check_positive,
    _f,
    _paper10_gain,
    estimator_system,
    pseudo_differentiator,
    quantization_variance,
    stage_time_constants,
)


# --------------------------------------------------------------------- noise gains

def torque_noise_gain(tau, ts, inertia=1.0, estimator: str = "direct", gain=None,
                      formula: str = "exact", form: str = "paper"):
    """G such that var(torque estimate) = G * q^2/12 [N^2 m^2 / rad^2].
    ``paper10`` is the printed formula and ignores ``estimator`` and ``form``.

    Args:
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        formula: "exact" (Lyapunov), "paper27" or "paper10" (as printed).
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        G [N^2 m^2 / rad^2].
    """
    _check_choice("formula", formula, FORMULAS)
    J2 = _f(inertia) ** 2
    if formula == "exact":
        return noise_gain(estimator_system(tau, ts, 1.0, estimator, gain, form)) * J2
    if formula == "paper10":
        return _paper10_gain(tau, ts) * J2
    t1, t2 = stage_time_constants(tau, estimator, gain)
    g1 = noise_gain(pseudo_differentiator(t1, ts, form))
    g2 = noise_gain(pseudo_differentiator(t2, ts, form))
    return g1 * g2 * J2


def torque_noise_std(bits, tau, ts, inertia, estimator: str = "direct", gain=None,
                     formula: str = "exact", form: str = "paper"):
    """sigma of the wheel-torque estimate [N m] from quantisation alone.

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        formula: "exact" (Lyapunov), "paper27" or "paper10" (as printed).
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        sigma [N m].
    """
    G = torque_noise_gain(tau, ts, inertia, estimator, gain, formula, form)
    return jnp.sqrt(G * quantization_variance(bits))


def velocity_noise_std(bits, tau, ts, form: str = "paper"):
    """sigma of the wheel-rate estimate (one stage) [rad/s], via Lyapunov.

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        sigma [rad/s].
    """
    return jnp.sqrt(output_variance(pseudo_differentiator(tau, ts, form), quantization_variance(bits)))


# ------------------------------------------------------------------ resolution rule

def required_bits(signal, tau, ts, inertia, estimator: str = "direct", gain=None,
                  formula: str = "exact", n_sigma=3.0, form: str = "paper"):
    """The real-valued least R with n_sigma * sigma(torque) <= S (10):

        2^R = (2 pi n_sigma / sqrt(12)) J sqrt(G) / S = sqrt(3) pi J sqrt(G) / S  (n_sigma = 3)

    ``formula="paper10"`` evaluates the printed (10) (which hard-codes n_sigma = 3 and
    the paper's form).  ``form="unit"``: the unit-ramp-gain discretisation (see the
    module docstring).  Differentiable.

    Args:
        signal: detection signal S [N m].
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        formula: "exact" (Lyapunov), "paper27" or "paper10" (as printed).
        n_sigma: multiple of sigma kept below S.
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        R [bit] (real-valued; differentiable).
    """
    for name, v in (("signal", signal), ("tau", tau), ("ts", ts), ("inertia", inertia),
                    ("n_sigma", n_sigma)):
        _check_positive(name, v)
    if gain is not None:
        _check_positive("gain", gain)
    _check_choice("formula", formula, FORMULAS)
    _check_choice("form", form, FORMS)
    S, J = _f(signal), _f(inertia)
    if formula == "paper10":
        _check_choice("estimator", estimator, ESTIMATORS)
        h = _f(ts) / _f(tau)
        arg = TWO_PI * J / (_f(tau) ** 2 * S) * jnp.sqrt(3.0 * jnp.exp(h) / (4.0 + jnp.exp(-h)))
        return jnp.log2(arg)
    G = torque_noise_gain(tau, ts, 1.0, estimator, gain, formula, form)
    return jnp.log2(TWO_PI * _f(n_sigma) / math.sqrt(12.0) * J * jnp.sqrt(G) / S)


def integer_bits(real_bits):
    """The integer encoder resolution to buy: ceil(R) (the least integer meeting the
    rule), computed with a 1e-9 guard against round-off at exact integers.

    Args:
        real_bits: the real-valued R.

    Returns:
        ceil(R) as an int array.
    """
    return np.ceil(np.asarray(real_bits, dtype=float) - 1e-9).astype(int)


def max_step_for_signal(signal, tau, ts, inertia, estimator: str = "direct", gain=None,
                        formula: str = "exact", n_sigma=3.0, form: str = "paper"):
    """The largest count width q [rad] meeting the rule: 2 pi / 2^R.

    Args:
        signal: detection signal S [N m].
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        formula: "exact" (Lyapunov), "paper27" or "paper10" (as printed).
        n_sigma: multiple of sigma kept below S.
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        q [rad].
    """
    return TWO_PI * jnp.exp2(-required_bits(signal, tau, ts, inertia, estimator, gain,
                                            formula, n_sigma, form))


__all__ = [
    "torque_noise_gain",
    "torque_noise_std",
    "velocity_noise_std",
    "required_bits",
    "integer_bits",
    "max_step_for_signal",
]
