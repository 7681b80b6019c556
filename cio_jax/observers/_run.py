"""From log arrays to observer samples, and the scan/vmap drivers (no jit here)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.model import VehicleParams, aero_force, input_wrench, rotor_drag_moment
from cio_jax.observers._types import ObserverSample


class EstimatorInputs(NamedTuple):
    """Sensor arrays of E episodes x T samples (body frame, SI, rotor speed rev/s).

    ``counts`` are the integer encoder counts (left, right) and ``counts_per_rev`` a
    scalar array (angle = 2 pi counts / counts_per_rev).  ``mode``: 0 flying, 1 rolling.
    ``velocity``: the body velocity relative to the air (E, T, 3) [m/s] for the drag
    model (``known_wrench``), or None: the drag is not subtracted and the force
    estimate contains it (docs/observers.md, "Aerodynamic drag").
    """

    accel: jnp.ndarray          # (E, T, 3)
    gyro: jnp.ndarray           # (E, T, 3)
    counts: jnp.ndarray         # (E, T, 2) int
    counts_per_rev: jnp.ndarray  # ()
    rotor_speed: jnp.ndarray    # (E, T, n_rotors)
    mode: jnp.ndarray           # (E, T) int
    velocity: jnp.ndarray | None = None   # (E, T, 3) body, air-relative [m/s]; None: no drag model


def known_wrench(vehicle: VehicleParams, n, velocity=None, gyro=None):
    """The forces the observers treat as known: the rotor input wrench (1-2) and, with a
    velocity, the vehicle's modelled aerodynamic drag (rotor drag at each hub and body
    drag, ``cio_jax.model.aero_force``, and the rotor drag's moment), so that the
    external force and moment estimates are the contact's alone.

    Args:
        vehicle: the vehicle (its ``drag_rotor``, ``drag_body``).
        n: rotor speeds (..., n_rotors) [rev/s].
        velocity: body velocity relative to the air (..., 3) [m/s], or None (no drag).
        gyro: body rate (..., 3) [rad/s] (the hubs' velocity), or None.

    Returns:
        (f (..., 3) [N], M (..., 3) [N m]), body frame; without a velocity exactly
        ``input_wrench(vehicle, n)``.
    """
    f, m = input_wrench(vehicle, n)
    if velocity is None:
        return f, m
    return f + aero_force(vehicle, n, velocity, gyro), m + rotor_drag_moment(vehicle, n, velocity, gyro)


#: samples over which the wheel rate at the start of a log is estimated (0.08 s at
#: 100 Hz: a 12-bit encoder resolves 0.02 rad/s; a log cut mid-motion starts with
#: the wheels spinning, and the observers must start from that rate, not from rest).
START_SAMPLES = 8


def start_increment(counts, counts_per_rev, dtype, gyro_y=None, dt=None, n: int = START_SAMPLES):
    """The encoder increment [rad] (..., 2) to assume for the interval before the first
    sample, so that the observers start at the wheels' logged rate (docs/observers.md,
    start-up).  With the pitch rate and ``dt``: the wheels' *absolute* rate (constant for
    a free wheel, whatever the body does) is the mean absolute increment over the first
    ``n`` intervals (gyro by the trapezoid), and the relative increment is that minus
    T_s gamma_y[0].  Without them: the mean relative increment.

    Args:
        counts: integer encoder counts (..., T, 2).
        counts_per_rev: counts per revolution.
        dtype: float dtype.
        gyro_y: the pitch rate (..., T) [rad/s] (optional).
        dt: T_s [s] (with ``gyro_y``).
        n: intervals averaged.

    Returns:
        The increment (..., 2) [rad].
    """
    c = jnp.asarray(counts)
    if c.shape[-2] < 2:
        return jnp.zeros(c.shape[:-2] + (2,), dtype)
    n = max(1, min(n, c.shape[-2] - 1))
    d = (c[..., n, :] - c[..., 0, :]).astype(dtype)             # integer difference, exact
    d = d * (jnp.asarray(2.0 * math.pi, dtype) / (n * jnp.asarray(counts_per_rev, dtype)))
    if gyro_y is not None and dt is not None:
        gy = jnp.asarray(gyro_y, dtype)
        trap = 0.5 * (gy[..., 0:n] + gy[..., 1:n + 1])          # interval means of gamma_y (trapezoid)
        d = d + (dt * (jnp.mean(trap, axis=-1) - gy[..., 0]))[..., None]
    return d


def samples_from_arrays(inputs: EstimatorInputs, vehicle: VehicleParams, dt=None) -> ObserverSample:
    """Per-sample observer inputs from estimator inputs, for any leading shape (E, T, ...):
    encoder increments in radians (from the integer counts, exact), rotor wrench from
    (1-2) plus the modelled drag when ``inputs.velocity`` is given (``known_wrench``).
    The first sample's increment is ``start_increment`` (the rate the log starts at).

    Args:
        inputs: ``EstimatorInputs``.
        vehicle: the vehicle.
        dt: T_s [s], for the exact free-wheel start (optional).

    Returns:
        ``ObserverSample`` (E, T, ...).
    """
    dtype = inputs.accel.dtype
    c = jnp.asarray(inputs.counts)
    dc = jnp.diff(c, axis=-2, prepend=c[..., :1, :])            # integer, exact
    dtheta = dc.astype(dtype) * (jnp.asarray(2.0 * math.pi, dtype) / jnp.asarray(inputs.counts_per_rev, dtype))
    dtheta = dtheta.at[..., 0, :].set(start_increment(c, inputs.counts_per_rev, dtype, inputs.gyro[..., 1], dt))
    v = None if inputs.velocity is None else jnp.asarray(inputs.velocity, dtype)
    f_in, m_in = known_wrench(vehicle, inputs.rotor_speed.astype(dtype), v, inputs.gyro)
    return ObserverSample(inputs.accel, inputs.gyro, dtheta, f_in, m_in, jnp.asarray(inputs.mode, jnp.int32))


def scan_episode(observer, samples, params):
    """Run ``observer`` over one episode.

    Args:
        observer: an ``Observer(init, step)``.
        samples: its samples, leading axis T.
        params: its parameters.

    Returns:
        The outputs, leading axis T.
    """
    carry0 = observer.init(jax.tree_util.tree_map(lambda x: x[0], samples), params)
    _, out = jax.lax.scan(lambda c, s: observer.step(c, s, params), carry0, samples)
    return out


def scan_batch(observer, samples, params):
    """Run ``observer`` over E episodes, ``params`` shared.

    Args:
        observer: an ``Observer(init, step)``.
        samples: its samples, leading axes (E, T).
        params: its parameters.

    Returns:
        The outputs, leading axes (E, T).
    """
    return jax.vmap(lambda s: scan_episode(observer, s, params))(samples)
