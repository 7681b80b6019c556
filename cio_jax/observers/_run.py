"""From log arrays to observer samples, and the scan/vmap drivers (no jit here)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.model.params import VehicleParams
from cio_jax.model.rotors import input_wrench
from cio_jax.observers._types import ObserverSample


class EstimatorInputs(NamedTuple):
    """Sensor arrays of E episodes x T samples (body frame, SI, rotor speed rev/s).

    ``counts`` are the integer encoder counts (left, right) and ``counts_per_rev`` a
    scalar array (angle = 2 pi counts / counts_per_rev).  ``mode``: 0 flying, 1 rolling.
    """

    accel: jnp.ndarray          # (E, T, 3)
    gyro: jnp.ndarray           # (E, T, 3)
    counts: jnp.ndarray         # (E, T, 2) int
    counts_per_rev: jnp.ndarray  # ()
    rotor_speed: jnp.ndarray    # (E, T, n_rotors)
    mode: jnp.ndarray           # (E, T) int


def samples_from_arrays(inputs: EstimatorInputs, vehicle: VehicleParams) -> ObserverSample:
    """Per-sample observer inputs (E, T, ...): encoder increments in radians (from the
    integer counts, exact), rotor wrench from (1-2).  Works for any leading shape."""
    dtype = inputs.accel.dtype
    c = jnp.asarray(inputs.counts)
    dc = jnp.diff(c, axis=-2, prepend=c[..., :1, :])            # integer, exact
    dtheta = dc.astype(dtype) * (jnp.asarray(2.0 * math.pi, dtype) / jnp.asarray(inputs.counts_per_rev, dtype))
    f_in, m_in = input_wrench(vehicle, inputs.rotor_speed.astype(dtype))
    return ObserverSample(inputs.accel, inputs.gyro, dtheta, f_in, m_in, jnp.asarray(inputs.mode, jnp.int32))


def scan_episode(observer, samples, params):
    """Run ``observer`` over one episode (samples with leading axis T)."""
    carry0 = observer.init(jax.tree_util.tree_map(lambda x: x[0], samples), params)
    _, out = jax.lax.scan(lambda c, s: observer.step(c, s, params), carry0, samples)
    return out


def scan_batch(observer, samples, params):
    """Run ``observer`` over E episodes (samples with leading axes E, T); ``params`` shared."""
    return jax.vmap(lambda s: scan_episode(observer, s, params))(samples)
