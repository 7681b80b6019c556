"""Collision detector (8): W[k], hysteresis, minimum duration, estimated normal.

    W[k] = w_f |f^|^2 + w_M |M^|^2 + w_we (M^_wl^2 + M^_wr^2)      [N^2]
    s[k] = sqrt(W[k])                                               [N]

Causal event logic (a scan step, branchless):

* raw hysteresis state: switches on when s > threshold_on, off when s < threshold_off
  (threshold_off <= threshold_on);
* ``run``: how long (seconds) the raw state has been on, counting the current sample
  as one sample period;
* ``in_event[k] = raw[k] and run[k] >= min_duration``: a crossing must last
  ``min_duration`` before it is declared (debounce), so the declared onset is the
  confirmation sample, never earlier (the EKF can use it at once);
* ``onset``/``offset``: rising/falling edges of ``in_event``;
* ``normal_hat[k] = f^/|f^|`` while in an event, zero otherwise (frictionless wall:
  the contact force points from the wall into the robot).

Weights, thresholds and the minimum duration are arrays (traced); which terms W
includes is static (``DetectorConfig.terms``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.model import VehicleParams
from cio_jax.observers import safe_sqrt, safe_unit

TERMS = ("force", "moment", "wheel")


class DetectorParams(NamedTuple):
    """The detector's traced parameters: weights (w_f, w_M, w_we), on/off thresholds [N], minimum duration [s]."""
    weights: jnp.ndarray        # (3,) w_f, w_M [1/m^2], w_we [1/m^2]
    threshold_on: jnp.ndarray   # on sqrt(W) [N]
    threshold_off: jnp.ndarray  # [N]
    min_duration: jnp.ndarray   # [s]


def detector_params(vehicle: VehicleParams, threshold_on=2.0, threshold_off=None, min_duration=0.02,
                    weights=None) -> DetectorParams:
    """The detector's parameters with the paper's weights.

    Args:
        vehicle: the vehicle (its dtype is the parameters').
        threshold_on: detection threshold on sqrt(W) [N].
        threshold_off: release threshold [N] (default 0.7 x ``threshold_on``).
        min_duration: minimum event duration [s].
        weights: (w_f, w_M, w_we) (default the paper's 1, 1/L^2, 1/r^2).

    Returns:
        ``DetectorParams``.
    """
    dtype = jnp.asarray(vehicle.total_mass).dtype
    f = lambda x: jnp.asarray(x, dtype=dtype)
    if weights is None:
        weights = jnp.stack([f(1.0), 1.0 / vehicle.half_shaft**2, 1.0 / vehicle.wheel_radius**2])
    th_on = f(threshold_on)
    th_off = 0.7 * th_on if threshold_off is None else f(threshold_off)
    return DetectorParams(f(weights), th_on, th_off, f(min_duration))


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Static: which terms of (8) W includes ("force", "moment", "wheel")."""

    terms: tuple = TERMS

    def __post_init__(self):
        terms = tuple(self.terms)
        object.__setattr__(self, "terms", terms)
        bad = [t for t in terms if t not in TERMS]
        if bad or not terms:
            raise ValueError(f"DetectorConfig.terms: expected a non-empty subset of {TERMS}, got {terms!r}")


def evaluation_function(f_hat, m_hat, mw_hat, weights, terms=TERMS):
    """The evaluation function W (8) [N^2], any leading shape.

    Args:
        f_hat: force estimate (..., 3).
        m_hat: moment estimate (..., 3).
        mw_hat: wheel-torque estimates (..., 2).
        weights: (w_f, w_M, w_we).
        terms: the terms of W to sum ("force", "moment", "wheel").

    Returns:
        W (...).
    """
    w = jnp.zeros(f_hat.shape[:-1], f_hat.dtype)
    if "force" in terms:
        w = w + weights[0] * jnp.sum(f_hat * f_hat, axis=-1)
    if "moment" in terms:
        w = w + weights[1] * jnp.sum(m_hat * m_hat, axis=-1)
    if "wheel" in terms:
        w = w + weights[2] * jnp.sum(mw_hat * mw_hat, axis=-1)
    return w


class DetectorState(NamedTuple):
    """The detector's carry: the hysteresis state, how long it has been on [s], the last declared state."""
    raw: jnp.ndarray       # () bool, hysteresis state
    run: jnp.ndarray       # () [s] time the raw state has been on
    in_event: jnp.ndarray  # () bool, previous sample's declared state


class DetectorOutput(NamedTuple):
    """One detector step's output: W [N^2], sqrt(W) [N], in-event, onset and offset flags, the normal (3,)."""
    W: jnp.ndarray
    sqrt_W: jnp.ndarray
    in_event: jnp.ndarray
    onset: jnp.ndarray
    offset: jnp.ndarray
    normal_hat: jnp.ndarray  # (3,)


def detector_init(dtype=jnp.float32) -> DetectorState:
    """The detector's state before the first sample.

    Args:
        dtype: float dtype of the running time.

    Returns:
        ``DetectorState`` (off).
    """
    return DetectorState(jnp.asarray(False), jnp.asarray(0.0, dtype), jnp.asarray(False))


def detector_step(s: DetectorState, f_hat, m_hat, mw_hat, params: DetectorParams, dt, terms=TERMS):
    """One causal detector step: W, hysteresis, minimum duration, the normal.

    Args:
        s: the previous ``DetectorState``.
        f_hat: force estimate (3,).
        m_hat: moment estimate (3,).
        mw_hat: wheel-torque estimates (2,).
        params: ``DetectorParams``.
        dt: sample time [s].
        terms: the terms of W (static).

    Returns:
        (``DetectorState``, ``DetectorOutput``).
    """
    W = evaluation_function(f_hat, m_hat, mw_hat, params.weights, terms)
    sw = safe_sqrt(W)
    raw = jnp.where(s.raw, sw > params.threshold_off, sw > params.threshold_on)
    run = jnp.where(raw, s.run + dt, jnp.zeros_like(s.run))
    # half a sample of slack so that min_duration = n T_s means exactly n samples
    in_event = raw & (run >= params.min_duration - 0.5 * dt)
    onset = in_event & ~s.in_event
    offset = ~in_event & s.in_event
    normal = jnp.where(in_event, safe_unit(f_hat), jnp.zeros_like(f_hat))
    return DetectorState(raw, run, in_event), DetectorOutput(W, sw, in_event, onset, offset, normal)
