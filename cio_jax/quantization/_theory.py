"""Encoder quantisation-noise theory (paper section 2.5 and Appendix A.2), exact.

Symbols (SI throughout): R encoder bits, q = 2 pi / 2^R [rad] the count width,
V = q^2/12 the variance of the quantisation error (uniform on [-q/2, q/2]; the
paper's "maximum error of 1/q" is a typo), T_s the sampling period, tau the time
constant of the pseudo-differentiator s/(1 + tau s), h = T_s/tau, a = e^(-h),
J the wheel spin inertia, S the detection signal [N m].

The discrete pseudo-differentiator is the paper's (25a, 25b), used as printed:

    x[k+1] = a x[k] + (1 - a) xi[k]        (25a: zero-order hold of (24))
    e[k]   = (xi[k] - x[k]) / tau          (25b: the paper's output equation)

i.e. A = a, b = 1 - a, c = -1/tau, d = 1/tau.  Its transfer function is
H(z) = (1/tau) (1 - z^-1) / (1 - a z^-1): a backward difference followed by a
one-pole low-pass.  Through the Lyapunov equation (21, 22) this gives (26)
*exactly*: sigma^2 = V * 2 / (tau^2 (1 + a)).

Its low-frequency (ramp) gain is h / (1 - e^(-h)) (1.0508 at h = 0.1), not 1: the
output equation (25b) uses the current sample with the lagged state, which is what
the paper wrote; ``derivative_gain`` reports it.  ``form="paper"`` (the default
everywhere) is (25b) as printed.  ``form="unit"`` is the unit-ramp-gain variant
y[k] = a y[k-1] + (1 - a)/T_s (xi[k] - xi[k-1]) -- the ZOH-exact low-pass of the
interval-mean rate, the default ``pd_form`` of ``cio_jax.observers`` -- which is
(25b) divided by h/(1 - e^-h): same pole, output matrices scaled, so its noise (and
its signal) is smaller by that factor per stage.

Two estimators of the wheel torque, each a 2-state cascade:

* ``"direct"``: J * (stage(tau) -> stage(tau)) applied to the encoder angle -- the
  paper's "2 times pseudo differential".  The paper's (27) squares the one-stage
  gain, i.e. treats the first stage's output as white.  It is not (a high-passed
  white noise is blue), and the exact value, from the 2-state Lyapunov equation,
  is larger by the factor (a + 3) / (2 (1 + a)) (1.0250 at h = 0.1, 1.2311 at h = 1,
  -> 3/2 as h -> inf, -> 1 as h -> 0).

* ``"momentum"``: the observer (5c) M = K [J w - J w(0) - int M dt], with w from
  one pseudo-differentiator of the angle.  Writing w_s = J w(0) + int M dt, it is
  dw_s/dt = K (J w - w_s), M = K (J w - w_s); discretised exactly (zero-order hold
  of J w[k]) this is w_s[k+1] = b w_s[k] + (1 - b) J w[k], M[k] = K (J w[k] - w_s[k]),
  b = e^(-K T_s): a (25) stage with tau = 1/K, applied to the momentum.  The
  observer differentiates once (it needs w, not dw/dt); its noise floor is J
  times a filtered single derivative of w, i.e. again a 2-stage cascade, here with
  time constants tau and 1/K.  With K_we = 10 /s and tau = 0.1 s (Table 1 and the
  worked example) the two estimators are the same filter.

Closed forms, for stage time constants t1, t2 (a = e^(-T_s/t1), b = e^(-T_s/t2)):

    exact:  sigma^2 = V 2 (3 - a - b - a b) / (t1^2 t2^2 (1 + a)(1 + b)(1 - a b))
    white:  sigma^2 = V 4 / (t1^2 t2^2 (1 + a)(1 + b))                    [(27) if t1 = t2]

Library functions are pure jax.numpy (differentiable in tau, T_s, R), no jit, no
global flags; call them with x64 enabled.  The noise gains and the resolution rule
(10) built on these stages are in ``_rule``.
"""

from __future__ import annotations

import math
import numbers

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.quantization._lyapunov import LTISystem, series

ESTIMATORS = ("direct", "momentum")
FORMULAS = ("exact", "paper27", "paper10")
"""``exact``: Lyapunov (21, 22) of the estimator's cascade.  ``paper27``: the paper's
white-input cascade (product of one-stage gains (26); equals (27) for ``direct``).
``paper10``: the printed resolution rule (10) and the noise law it implies; the paper
states (10) for the double pseudo-differentiator only, so it ignores ``estimator``."""

TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- checks

def _check_positive(name: str, v) -> None:
    """Validate concrete inputs (Python / NumPy numbers); traced values pass."""
    if isinstance(v, bool):
        raise ConfigError(f"expected a finite number > 0, got {v!r}", field=name)
    if isinstance(v, numbers.Real) or isinstance(v, np.ndarray):
        arr = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ConfigError(f"expected a finite number > 0, got {v!r}", field=name)


def _check_choice(name: str, v, choices) -> None:
    if v not in choices:
        raise ConfigError(f"expected one of {', '.join(choices)}, got {v!r}", field=name)


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


# ------------------------------------------------------------------ quantisation

def quantization_step(bits):
    """q = 2 pi / 2^R [rad] (R may be real-valued).

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).

    Returns:
        q [rad].
    """
    return TWO_PI * jnp.exp2(-_f(bits))


def quantization_variance(bits):
    """V = q^2 / 12 (23).

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).

    Returns:
        V [rad^2].
    """
    return quantization_step(bits) ** 2 / 12.0


def bits_from_step(q):
    """R = log2(2 pi / q).

    Args:
        q: count width [rad].

    Returns:
        R [bit].
    """
    return jnp.log2(TWO_PI / _f(q))


# ------------------------------------------------------------------ state space

FORMS = ("paper", "unit")


def _form_scale(h, form):
    """Output scaling of the ``unit`` form: (1 - e^-h)/h (1 for ``paper``)."""
    _check_choice("form", form, FORMS)
    return 1.0 if form == "paper" else -jnp.expm1(-h) / h


def pseudo_differentiator(tau, ts, form: str = "paper") -> LTISystem:
    """(25a, 25b): A = a, b = 1 - a, c = -1/tau, d = 1/tau, a = e^(-T_s/tau).
    ``form="unit"``: c and d times tau (1 - a)/T_s (unit ramp gain).

    Args:
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The one-stage ``LTISystem``.
    """
    tau, ts = _f(tau), _f(ts)
    a = jnp.exp(-ts / tau)
    k = _form_scale(ts / tau, form)
    return LTISystem(A=a.reshape(1, 1), b=(1.0 - a).reshape(1), c=(-k / tau).reshape(1),
                     d=k / tau)


def momentum_observer(gain, ts, form: str = "paper") -> LTISystem:
    """The wheel-torque observer (5c) as a discrete system from the momentum J w[k]
    to M[k], exact zero-order-hold discretisation of the held J w[k] (see module
    docstring).  It is ``pseudo_differentiator(1/gain, ts)``, written out from the
    observer.  ``form="unit"`` holds the interval-mean rate (p[k] - p[k-1])/T_s
    instead (``cio_jax.observers``' discretisation): output times (1 - b)/(K T_s).

    Args:
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        ts: sampling period T_s [s].
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The observer's ``LTISystem``.
    """
    gain, ts = _f(gain), _f(ts)
    b = jnp.exp(-gain * ts)
    k = _form_scale(gain * ts, form)
    return LTISystem(A=b.reshape(1, 1), b=(1.0 - b).reshape(1), c=(-k * gain).reshape(1),
                     d=k * gain)


def _scaled(sys: LTISystem, k) -> LTISystem:
    return LTISystem(sys.A, sys.b, k * sys.c, k * sys.d)


def estimator_system(tau, ts, inertia=1.0, estimator: str = "direct", gain=None,
                     form: str = "paper") -> LTISystem:
    """Encoder angle [rad] -> wheel-torque estimate [N m] (2 states).

    ``direct``: J * stage(tau) -> stage(tau).  ``momentum``: stage(tau) -> J ->
    observer(gain).  ``gain`` (K_we [1/s]) is required for ``momentum``.

    Args:
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").
        form: "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The two-state ``LTISystem``.

    Raises:
        ConfigError: an input out of range or an unknown choice (names it).
    """
    _check_choice("estimator", estimator, ESTIMATORS)
    first = pseudo_differentiator(tau, ts, form)
    if estimator == "direct":
        second = pseudo_differentiator(tau, ts, form)
    else:
        if gain is None:
            raise ConfigError("the momentum estimator needs K_we [1/s], got None", field="gain")
        second = momentum_observer(gain, ts, form)
    return _scaled(series(first, second), _f(inertia))


def stage_time_constants(tau, estimator: str = "direct", gain=None):
    """(t1, t2) of the estimator's two stages.

    Args:
        tau: pseudo-differentiator time constant tau [s].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum" (observer (5c)).
        gain: K_we of the momentum observer [1/s] (required for "momentum").

    Returns:
        ``(t1, t2)`` [s].

    Raises:
        ConfigError: an input out of range or an unknown choice (names it).
    """
    _check_choice("estimator", estimator, ESTIMATORS)
    if estimator == "direct":
        return _f(tau), _f(tau)
    if gain is None:
        raise ConfigError("the momentum estimator needs K_we [1/s], got None", field="gain")
    return _f(tau), 1.0 / _f(gain)


# ----------------------------------------------------------------- closed forms

def one_stage_variance(bits, tau, ts):
    """(26): sigma^2 = q^2 e^h / (6 tau^2 (e^h + 1)) [rad^2/s^2] -- exact for (25).

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].

    Returns:
        sigma^2 [rad^2/s^2].
    """
    q, tau, h = quantization_step(bits), _f(tau), _f(ts) / _f(tau)
    return q**2 * jnp.exp(h) / (6.0 * tau**2 * (jnp.exp(h) + 1.0))


def two_stage_variance_paper(bits, tau, ts):
    """(27) as printed: q^2 e^(2h) / (3 tau^4 (e^h + 1)^2) -- (26) applied twice.

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].

    Returns:
        sigma^2 [rad^2/s^4].
    """
    q, tau, h = quantization_step(bits), _f(tau), _f(ts) / _f(tau)
    return q**2 * jnp.exp(2 * h) / (3.0 * tau**4 * (jnp.exp(h) + 1.0) ** 2)


def two_stage_variance_exact(bits, tau, ts):
    """Exact variance of the (25)-(25) cascade: q^2 (a + 3) / (6 tau^4 (1 + a)^3).

    Args:
        bits: encoder resolution R [bit] (real-valued allowed; arrays broadcast).
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].

    Returns:
        sigma^2 [rad^2/s^4].
    """
    q, tau = quantization_step(bits), _f(tau)
    a = jnp.exp(-_f(ts) / tau)
    return q**2 * (a + 3.0) / (6.0 * tau**4 * (1.0 + a) ** 3)


def cascade_ratio(t1, t2, ts):
    """exact / white-input variance of a 2-stage cascade:
    (3 - a - b - a b) / (2 (1 - a b)); (a + 3) / (2 (1 + a)) for t1 = t2.

    Args:
        t1: time constant of the first stage [s].
        t2: time constant of the second stage [s] (1/K_we for the momentum observer).
        ts: sampling period T_s [s].

    Returns:
        The ratio (1 for white stages).
    """
    a, b = jnp.exp(-_f(ts) / _f(t1)), jnp.exp(-_f(ts) / _f(t2))
    return (3.0 - a - b - a * b) / (2.0 * (1.0 - a * b))


def derivative_gain(tau, ts):
    """Ramp (low-frequency) gain of (25): h / (1 - e^(-h)); 1 in continuous time.

    Args:
        tau: pseudo-differentiator time constant tau [s].
        ts: sampling period T_s [s].

    Returns:
        The gain (1 in continuous time).
    """
    h = _f(ts) / _f(tau)
    return h / (-jnp.expm1(-h))


def _paper10_gain(tau, ts):
    """Noise gain implied by the printed (10): 4 / (tau^4 a (4 + a)) [1/s^4]
    (where the algebra of (27) gives 4 / (tau^4 (1 + a)^2))."""
    tau = _f(tau)
    a = jnp.exp(-_f(ts) / tau)
    return 4.0 / (tau**4 * a * (4.0 + a))


__all__ = [
    "ESTIMATORS",
    "FORMULAS",
    "FORMS",
    "quantization_step",
    "quantization_variance",
    "bits_from_step",
    "pseudo_differentiator",
    "momentum_observer",
    "estimator_system",
    "stage_time_constants",
    "one_stage_variance",
    "two_stage_variance_paper",
    "two_stage_variance_exact",
    "cascade_ratio",
    "derivative_gain",
]
