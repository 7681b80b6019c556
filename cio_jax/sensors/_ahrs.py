"""An onboard attitude reference (AHRS): a Mahony complementary filter run on the
simulated IMU, as a flight controller or an IMU with orientation output does.

Per sample k (body rates ω, specific force a, both as the IMU reports them):

    v   = R(q)ᵀ e_z                        predicted gravity direction ("up"), body
    e_a = w(|a|) · (a/|a| × v)             tilt error; w fades the correction out when
                                            |a| is far from g (impacts, hard manoeuvres)
    e_h = wrap(ψ_ref − ψ(q)) · v           heading error (a magnetometer-like yaw
                                            reference ψ_ref = true yaw + white noise)
    b  ← b + k_i (e_a + e_h) T_s            minus the gyro-bias estimate (integral term)
    q  ← q ⊗ exp(½ (ω + b + k_p e_a + k_h e_h) T_s)

so the tilt follows the gyro at high frequency and the accelerometer's gravity
direction below k_p (1 rad/s by default): its errors are those of a real AHRS —
tilt pulled by sustained horizontal acceleration, a slow bias transient, heading noise
filtered by k_h.  It starts at the true attitude (an AHRS that has converged before
the log starts).  Pure JAX, scanned over time, vmapped over episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cio_jax.geometry import GRAVITY, quat_from_axis_angle, quat_mul, quat_to_rot, yaw_from_quat

#: |a| deviation from g (fraction) at which the accelerometer correction is fully off
ACCEL_GATE = 0.25


def _wrap(a):
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def mahony_step(q, b, a, w, yref, dt, kp, ki, k_heading):
    """One Mahony update (the body of ``mahony_ahrs``'s scan, for online use).

    Args:
        q: attitude estimate (4,), world-from-body (w, x, y, z).
        b: gyro-bias estimate (3,) [rad/s].
        a: accelerometer reading (3,) [m/s^2].
        w: gyro reading (3,) [rad/s].
        yref: heading reference [rad].
        dt: sample interval [s].
        kp: tilt correction gain [1/s].
        ki: gyro-bias integral gain [1/s^2].
        k_heading: heading correction gain [1/s].

    Returns:
        The updated ``(q, b)``.
    """
    R = quat_to_rot(q)
    v = R[2]                                          # Rᵀ e_z: third row of R
    na = jnp.sqrt(jnp.sum(a * a))
    gate = jnp.clip(1.0 - jnp.abs(na / GRAVITY - 1.0) / ACCEL_GATE, 0.0, 1.0)
    e_a = gate * jnp.cross(a / jnp.maximum(na, 1e-9), v)
    e_h = _wrap(yref - yaw_from_quat(q)) * v
    b = b + ki * (e_a + e_h) * dt
    q = quat_mul(q, quat_from_axis_angle((w + b + kp * e_a + k_heading * e_h) * dt))
    q = q / jnp.sqrt(jnp.sum(q * q))
    return q, b


def mahony_ahrs(accel, gyro, dt, q0, yaw_ref, kp, ki, k_heading):
    """A Mahony AHRS over whole episodes (scan over time, vmapped over episodes).

    Args:
        accel: accelerometer readings (E, T, 3) [m/s^2].
        gyro: gyro readings (E, T, 3) [rad/s].
        dt: sample interval [s].
        q0: initial attitude (E, 4) (w, x, y, z).
        yaw_ref: heading reference (E, T) [rad].
        kp: tilt correction gain [1/s] (an array: traced).
        ki: gyro-bias integral gain [1/s^2].
        k_heading: heading correction gain [1/s].

    Returns:
        Attitude (E, T, 4) (w, x, y, z); sample 0 is ``q0``.
    """

    def episode(a_e, w_e, q_start, yref_e):
        def step(carry, x):
            q, b = mahony_step(*carry, *x, dt, kp, ki, k_heading)
            return (q, b), q

        # the output at sample 0 is the start attitude; later ones after each update
        (_, _), qs = jax.lax.scan(step, (q_start, jnp.zeros_like(w_e[0])), (a_e[1:], w_e[1:], yref_e[1:]))
        return jnp.concatenate([q_start[None], qs], axis=0)

    return jax.vmap(episode)(accel, gyro, q0, yaw_ref)
