"""Drag fit, inputs: the body-frame velocity (truth or a reference, rotated and read ahead),
the rotor speeds, and the free-flight samples (docs/sysid.md, "Drag fitting")."""

from __future__ import annotations

import numpy as np

from cio_jax.geometry import hover_speed, quat_to_rot
from cio_jax.io import FlightLog
from cio_jax.model import VehicleConfig
from cio_jax.sysid._drag_types import DragOptions
from cio_jax.sysid._prepare import free_flight_mask
from cio_jax.sysid._types import FitOptions, SysidError

_NO_VELOCITY = ("the log has no velocity reference: drag fitting needs the body velocity, from /truth/velocity (a "
                "simulated log), /reference/velocity or /reference/velocity_body (motion capture, or the flight "
                "stack's GPS-aided estimate, e.g. the px4_ulog or px4_ulog_gps import mapping)")


# --------------------------------------------------------------------------- inputs

def _advance(x: np.ndarray, t: np.ndarray, delay: float) -> np.ndarray:
    """x(t + delay) per episode and component by linear interpolation (NaN outside, and
    next to invalid samples)."""
    if delay == 0.0:
        return x
    out = np.full_like(x, np.nan)
    for e in range(x.shape[0]):
        for k in range(x.shape[-1]):
            ok = np.isfinite(x[e, :, k])
            if ok.sum() < 2:
                continue
            ts = t[e] + delay
            y = np.interp(ts, t[e], np.where(ok, x[e, :, k], 0.0))
            bad = np.interp(ts, t[e], (~ok).astype(float)) > 0
            inside = (ts >= t[e, 0]) & (ts <= t[e, -1])
            out[e, :, k] = np.where(inside & ~bad, y, np.nan)
    return out


def has_velocity(log: FlightLog) -> bool:
    """Whether a drag fit can run on the log: truth or reference velocity with a valid sample.

    Args:
        log: the flight log.

    Returns:
        True when ``body_velocity(log)`` finds a velocity with at least one valid sample.
    """
    try:
        return bool(body_velocity(log)[1].any())
    except SysidError:
        return False


def body_velocity(log: FlightLog, which: str = "auto", delay_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, str]:
    """The body-frame velocity a drag fit uses, where it is valid, and what it is.

    Args:
        log: the flight log.
        which: ``"auto"`` (truth if the log has /truth/velocity, else the reference),
            ``"truth"`` or ``"reference"``.
        delay_s: a reference's lag behind the IMU [s]: the reference is read at
            t + delay_s (before it is rotated by the attitude at t); not applied to truth.

    Returns:
        ``(v, valid, source)``: (E, T, 3) [m/s], (E, T) bool, a description.

    Raises:
        SysidError: no such velocity (field named), or a world-frame reference without
            an attitude to rotate it (field ``/imu/attitude``).
    """
    truth_v = None if log.truth is None else log.truth.velocity
    ref = log.reference
    has_ref = ref is not None and (ref.velocity is not None or ref.velocity_body is not None)
    if which == "truth" or (which == "auto" and truth_v is not None):
        if truth_v is None:
            raise SysidError("the log has no truth velocity (velocity='truth')", field="/truth/velocity")
        v = np.asarray(truth_v, np.float64)
        return v, np.all(np.isfinite(v), axis=-1), "truth (/truth/velocity, body frame)"
    if not has_ref:
        raise SysidError(_NO_VELOCITY, field="/reference/velocity")
    if ref.velocity_body is not None:
        v = _advance(ref.data("velocity_body"), np.asarray(log.time, np.float64), delay_s)
        return v, np.all(np.isfinite(v), axis=-1), f"reference {ref.describe()}, body frame"
    vw = _advance(ref.data("velocity"), np.asarray(log.time, np.float64), delay_s)
    q, qname = None, ""
    if ref.quat is not None:
        q, qname = ref.data("quat"), "the reference's attitude"
    if q is None or not np.isfinite(q).any():
        if log.attitude is None:
            raise SysidError("the reference velocity is in the world frame and the log has no attitude to rotate it "
                             "into the body frame", field="/imu/attitude")
        q = np.asarray(log.attitude, np.float64)
        if log.attitude_valid is not None:
            q = np.where(np.asarray(log.attitude_valid, bool)[..., None], q, np.nan)
        qname = "/imu/attitude"
    R = quat_to_rot(np.nan_to_num(q, nan=1.0))
    v = np.einsum("etji,etj->eti", R, vw)                     # R^T v_world
    valid = np.all(np.isfinite(vw), axis=-1) & np.all(np.isfinite(q), axis=-1)
    return v, valid, f"reference {ref.describe()}, world frame, rotated by {qname}"


def rotor_speeds(log: FlightLog, cfg: VehicleConfig, which: str = "auto") -> tuple[np.ndarray, str]:
    """Rotor speeds for the rotor-drag term: logged, else the hover speed (said so).

    Args:
        log: the flight log.
        cfg: the vehicle.
        which: ``"auto"`` or ``"hover"``.

    Returns:
        ``(n, source)``: (E, T, R) [rev/s] and a description.
    """
    E, T = log.time.shape
    if which == "auto" and log.rotor_speed is not None:
        n = np.asarray(log.rotor_speed, np.float64)
        if log.rotor_valid is not None:
            n = np.where(np.asarray(log.rotor_valid, bool)[..., None], n, np.nan)
        return n, "logged (/rotor/speed)"
    p = cfg.params()
    n_h = float(hover_speed(cfg.total_mass, cfg.c_t, float(np.sum(np.asarray(p.rotor_axis)[:, 2]))))
    why = "" if which == "hover" else " (the log has no /rotor/speed)"
    return np.full((E, T, cfg.n_rotors), n_h), f"the vehicle's hover speed {n_h:.4g} rev/s on every rotor{why}"


def free_samples(log: FlightLog, cfg: VehicleConfig, opts: DragOptions) -> tuple[np.ndarray, dict]:
    """Free flight for the drag fit: the thrust fit's rule (mode 0, no truth contact, rotors
    not idle), with ``rotor_gate=False`` the rotors' rule left out (a log whose rotor data
    the vehicle's map does not fit), and a log without rotor data gated by its mode alone."""
    inputs = "speed" if log.rotor_speed is not None else ("pwm" if log.rotor_pwm is not None else None)
    fo = FitOptions(guard_s=opts.guard_s, min_input_frac=opts.min_input_frac, use_truth=opts.use_truth)
    if opts.rotor_gate and inputs is not None:
        return free_flight_mask(log, cfg, inputs, fo)
    gated = log.replace(rotor_speed=np.full(log.time.shape + (cfg.n_rotors,), np.inf), rotor_pwm=None)
    mask, flags = free_flight_mask(gated, cfg, "speed", fo)
    flags.pop("rotors idle", None)
    return mask, flags


def world_from_body(log: FlightLog) -> np.ndarray:
    """World-from-body rotations (E, T, 3, 3) for the wind columns: the reference's attitude,
    else /imu/attitude, else the truth's (invalid samples: identity; they are not used).

    Raises:
        SysidError: the log has no attitude (field ``/imu/attitude``).
    """
    ref, q = log.reference, None
    if ref is not None and ref.quat is not None:
        q = ref.data("quat")
    if (q is None or not np.isfinite(q).any()) and log.attitude is not None:
        q = np.asarray(log.attitude, np.float64)
    if q is None and log.truth is not None and log.truth.quat is not None:
        q = np.asarray(log.truth.quat, np.float64)
    if q is None:
        raise SysidError("a wind fit needs the attitude (the wind is constant in the world frame)",
                         field="/imu/attitude")
    ok = np.all(np.isfinite(q), axis=-1, keepdims=True)
    return quat_to_rot(np.where(ok, q, np.array([1.0, 0.0, 0.0, 0.0])))
