"""From a ``cio_jax.io.FlightLog`` to estimator inputs, with errors that name the field."""

from __future__ import annotations

import json

import numpy as np
import jax.numpy as jnp

from cio_jax.errors import ConfigError, SchemaError
from cio_jax.geometry import quat_to_rot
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


def inputs_from_log(log, vehicle=None, dtype=None, drag: str = "auto") -> tuple[EstimatorInputs, float]:
    """Estimator inputs from a Rollocopter FlightLog (IMU, encoders, rotor speed or PWM).

    Args:
        log: the FlightLog.
        vehicle: ``VehicleParams`` to convert PWM to rotor speed (needed for a PWM-only
            log) and whose drag coefficients the observers subtract (None: the log's
            vehicle config).
        dtype: float dtype (default JAX's default float).
        drag: ``"auto"``: the inputs carry the velocity ``drag_velocity`` finds (the
            observers then subtract the modelled drag); ``"off"``: no velocity.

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
    v = None
    if drag == "auto":
        drag_of = vehicle if vehicle is not None else (log.vehicle() if getattr(log, "vehicle_toml", "") else None)
        v = None if drag_of is None else drag_velocity(log, drag_of)[0]
    elif drag != "off":
        raise ConfigError(f"expected 'auto' or 'off', got {drag!r}", field="drag")
    inputs = EstimatorInputs(jnp.asarray(log.accel, dtype), jnp.asarray(log.gyro, dtype),
                             jnp.asarray(np.asarray(log.encoder_counts)), jnp.asarray(log.counts_per_rev, dtype),
                             n, jnp.asarray(np.asarray(log.mode), jnp.int32),
                             None if v is None else jnp.asarray(v, dtype))
    return inputs, dt


def _has_drag(vehicle) -> bool:
    """A VehicleConfig's ``has_drag``, or non-zero drag coefficients of VehicleParams."""
    if hasattr(vehicle, "has_drag"):
        return bool(vehicle.has_drag)
    return bool(np.any(np.asarray(vehicle.drag_rotor) != 0) or np.any(np.asarray(vehicle.drag_body) != 0))


def _simulated_without_drag(log) -> bool:
    """True for a log of ``cio_jax.sim`` (or of the navigation loop, whose physics has no
    drag) whose generator record says drag was off."""
    try:
        gen = json.loads(getattr(log, "generator_json", "") or "{}")
    except (TypeError, ValueError):
        return False
    return (isinstance(gen, dict) and gen.get("generator") in ("cio_jax.sim", "cio_jax.navigation")
            and isinstance(gen.get("settings"), dict) and gen["settings"].get("drag") is False)


def drag_velocity(log, cfg) -> tuple[np.ndarray | None, str]:
    """The body velocity the detector's drag model uses on a log, and where it came from.

    The force observer's estimate contains the vehicle's aerodynamic drag (rotor drag
    ~ mu v and body drag ~ |v| v); the observers subtract the modelled drag when they
    are given a velocity (``EstimatorInputs.velocity``).  In order of preference:

    1. the log's velocity reference (``/reference/velocity_body``, or
       ``/reference/velocity`` rotated into the body by ``/reference/quat`` or the
       log's attitude): motion capture or the flight stack's GPS-aided estimate;
       samples without one get no subtraction (velocity 0 there);
    2. a simulated log's true velocity (the analogue of the motion-capture loop that
       flies the simulated vehicle);
    3. none: no subtraction, stated (also for a log simulated with drag off).

    Still air is assumed (a wind reads as a slowly varying external force).

    Args:
        log: the FlightLog.
        cfg: the VehicleConfig (no ``[drag]`` table: nothing to subtract), or
            ``VehicleParams`` (zero drag coefficients: nothing to subtract).

    Returns:
        (velocity (E, T, 3) [m/s] float64 or None, a sentence saying which).
    """
    if not _has_drag(cfg):
        return None, "no drag model: the vehicle config has no [drag] table"
    if _simulated_without_drag(log):
        return None, "drag not subtracted: the log was simulated without drag"
    ref = getattr(log, "reference", None)
    if ref is not None:
        v = ref.data("velocity_body")
        frame = "body"
        if v is None and ref.velocity is not None:
            q = ref.data("quat") if ref.quat is not None else (
                None if log.attitude is None else np.asarray(log.attitude, np.float64))
            if q is not None:
                vw = ref.data("velocity")
                qn = q / np.linalg.norm(q, axis=-1, keepdims=True)
                v = np.einsum("etji,etj->eti", quat_to_rot(np.nan_to_num(qn)), vw)
                v = np.where(np.isfinite(q).all(-1, keepdims=True), v, np.nan)
                frame = "world, rotated into the body"
        if v is not None:
            ok = np.isfinite(v).all(axis=-1)
            return (np.where(ok[..., None], v, 0.0),
                    f"modelled drag subtracted with the {ref.describe()} velocity ({frame}; "
                    f"{100.0 * ok.mean():.0f} % of samples, none subtracted elsewhere)")
    tr = log.truth
    if tr is not None and tr.velocity is not None:
        return (np.asarray(tr.velocity, np.float64),
                "modelled drag subtracted with the simulation's true velocity (still air assumed)")
    return None, "drag not subtracted: the log has no velocity reference (the force estimate contains it)"
