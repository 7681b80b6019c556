"""From a ``cio_jax.io.FlightLog`` to estimator inputs, with errors that name the field."""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from cio_jax.errors import SchemaError
from cio_jax.model import pwm_to_speed
from cio_jax.observers import EstimatorInputs

# Relative spread of the sample interval above which a log is refused (the observers'
# exact ZOH discretisation assumes one T_s).
DT_TOLERANCE = 0.05


def log_sample_time(log) -> float:
    """The log's sample time T_s (the median interval).

    Args:
        log: the FlightLog.

    Returns:
        T_s [s].

    Raises:
        SchemaError: (``/time``) fewer than 2 samples per episode, or an interval
            off the median by more than ``DT_TOLERANCE``.
    """
    t = np.asarray(log.time, np.float64)
    if t.shape[-1] < 2:
        raise SchemaError(f"/time: need at least 2 samples per episode, got {t.shape[-1]}")
    d = np.diff(t, axis=-1)
    dt = float(np.median(d))
    spread = float(np.max(np.abs(d - dt))) / dt
    if spread > DT_TOLERANCE:
        e, k = np.unravel_index(int(np.argmax(np.abs(d - dt))), d.shape)
        raise SchemaError(f"/time: sample interval not uniform (median {dt:.6g} s, {d[e, k]:.6g} s in episode "
                          f"{e} at sample {k}); the observers need one sample time (resample the log)")
    return dt


def inputs_from_log(log, vehicle=None, dtype=None) -> tuple[EstimatorInputs, float]:
    """Estimator inputs from a Rollocopter FlightLog (IMU, encoders, rotor speed or PWM).

    Args:
        log: the FlightLog.
        vehicle: ``VehicleParams`` to convert PWM to rotor speed (needed for a PWM-only log).
        dtype: float dtype (default JAX's default float).

    Returns:
        (``EstimatorInputs``, T_s [s]).

    Raises:
        SchemaError: naming the dataset that is missing, or a non-uniform ``/time``.
    """
    for name, x in (("/imu/accel", log.accel), ("/imu/gyro", log.gyro), ("/mode", log.mode)):
        if x is None:
            raise SchemaError(f"{name}: missing from the log (needed by the observers)")
    if log.encoder_counts is None:
        raise SchemaError("/encoder/counts: missing from the log (source "
                          f"{log.source!r}) (needed by the wheel-torque (5c), moment (5b) and rolling observers)")
    if log.counts_per_rev is None:
        raise SchemaError("/encoder/counts@counts_per_rev: missing (needed to turn counts into angles)")
    dtype = dtype or jnp.result_type(float)
    if log.rotor_speed is not None:
        n = jnp.asarray(log.rotor_speed, dtype)
    elif log.rotor_pwm is not None:
        if vehicle is None:
            raise SchemaError("/rotor/pwm: the log has PWM only; a vehicle config is needed to convert it")
        n = pwm_to_speed(vehicle, jnp.asarray(log.rotor_pwm, dtype))
    else:
        raise SchemaError(f"/rotor/speed or /rotor/pwm: missing from the log (source {log.source!r}) "
                          "(needed for the input wrench f_in, M_in)")
    dt = log_sample_time(log)
    inputs = EstimatorInputs(jnp.asarray(log.accel, dtype), jnp.asarray(log.gyro, dtype),
                             jnp.asarray(np.asarray(log.encoder_counts)), jnp.asarray(log.counts_per_rev, dtype),
                             n, jnp.asarray(np.asarray(log.mode), jnp.int32))
    return inputs, dt
