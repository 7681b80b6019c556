"""The JAX parameter pytree of the vehicle.

Every field is an array (traced): changing a mass, a gain or a thrust coefficient
never recompiles.  Sizes (number of rotors) are shapes, hence static.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class VehicleParams(NamedTuple):
    """The vehicle's parameters as JAX arrays (a pytree: traced, so sweeps over them
    do not recompile).  Build it with ``VehicleConfig.params()``; the fields carry their
    units in the source (masses, inertias, C_T, C_Q, rotor geometry, PWM map, wheel
    geometry, observer gains K_f, K_M, K_we, rotor and body drag).
    """
    total_mass: jnp.ndarray           # m_t [kg]
    wheel_mass: jnp.ndarray           # m_w [kg]
    body_inertia: jnp.ndarray         # (3,) diag, body alone [kg m^2]
    c_t: jnp.ndarray                  # C_T [N/(rev/s)^2]
    c_q: jnp.ndarray                  # C_Q [N m/(rev/s)^2]
    rotor_pos: jnp.ndarray            # (n, 3) body frame [m]
    rotor_axis: jnp.ndarray           # (n, 3) unit thrust axes, body frame
    rotor_spin: jnp.ndarray           # (n,) +1 / -1
    max_rotor_speed: jnp.ndarray      # [rev/s]
    motor_time_constant: jnp.ndarray  # [s]
    pwm_coeffs: jnp.ndarray           # (3,) a, b, c of T = a pwm^2 + b pwm + c
    wheel_radius: jnp.ndarray         # r [m]
    wheel_spin_inertia: jnp.ndarray   # J [kg m^2]
    wheel_transverse_inertia: jnp.ndarray  # [kg m^2]
    half_shaft: jnp.ndarray           # L [m]
    bearing_damping: jnp.ndarray      # [N m s/rad]
    gains: jnp.ndarray                # (3,) K_f, K_M, K_we [1/s]
    drag_rotor: jnp.ndarray           # k_r: rotor drag per rotor [N s/m per rev/s] (model.drag)
    drag_body: jnp.ndarray            # (3,) 1/2 rho C_d A per body axis [kg/m] (model.drag)

    @classmethod
    def from_config(cls, cfg, dtype=None) -> "VehicleParams":
        """The parameters of a vehicle config.

        Args:
            cfg: the ``VehicleConfig``.
            dtype: the array dtype (default: JAX's default float).

        Returns:
            The ``VehicleParams``.
        """
        az = np.deg2rad(np.asarray(cfg.rotor_azimuth_deg, dtype=np.float64))
        rho = cfg.arm_length
        pos = np.stack([rho * np.cos(az), rho * np.sin(az),
                        cfg.layer_offset * np.asarray(cfg.rotor_layer, dtype=np.float64)], axis=-1)
        axis = np.tile(np.array([0.0, 0.0, 1.0]), (cfg.n_rotors, 1))
        f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
        # Without wheels (an ordinary multirotor) every wheel mass and inertia is 0, so
        # the wheel terms of I_sys, H and (5c) vanish; half_shaft and wheel_radius then
        # carry the rotor arm l, the length of the detector's moment weight w_M = 1/l^2
        # (VehicleConfig.moment_arm), and are never used as wheel geometry.
        arm = getattr(cfg, "moment_arm", cfg.half_shaft)
        radius = cfg.wheel_radius if getattr(cfg, "has_wheels", True) else cfg.arm_length
        return cls(
            total_mass=f(cfg.total_mass),
            wheel_mass=f(cfg.wheel_mass),
            body_inertia=f(cfg.body_inertia),
            c_t=f(cfg.c_t),
            c_q=f(cfg.c_q),
            rotor_pos=f(pos),
            rotor_axis=f(axis),
            rotor_spin=f(np.asarray(cfg.rotor_spin, dtype=np.float64)),
            max_rotor_speed=f(cfg.max_rotor_speed),
            motor_time_constant=f(cfg.motor_time_constant),
            pwm_coeffs=f([cfg.pwm.a, cfg.pwm.b, cfg.pwm.c]),
            wheel_radius=f(radius),
            wheel_spin_inertia=f(cfg.wheel_spin_inertia),
            wheel_transverse_inertia=f(cfg.wheel_transverse_inertia),
            half_shaft=f(arm),
            bearing_damping=f(cfg.bearing_damping),
            gains=f([cfg.force_gain, cfg.moment_gain, cfg.wheel_torque_gain]),
            drag_rotor=f(getattr(cfg, "drag_rotor", 0.0)),
            drag_body=f(0.5 * cfg.air_density
                        * np.asarray(getattr(cfg, "drag_body_cda", (0.0, 0.0, 0.0)), dtype=np.float64)),
        )


def system_inertia(p: VehicleParams) -> jnp.ndarray:
    """I_sys about the system CoM, body axes (paper section 3).

    I_sys = I_body + 2 diag(J_t, 0, J_t) + 2 m_w L^2 diag(1, 0, 1) + 2 J e_y e_y^T.
    The wheel spin J appears here because the wheels turn with the body about y
    (gamma_y); their spin relative to the body enters H separately.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).

    Returns:
        (3, 3) [kg m^2].
    """
    jt, j = p.wheel_transverse_inertia, p.wheel_spin_inertia
    orb = 2.0 * p.wheel_mass * p.half_shaft**2
    d = p.body_inertia + jnp.stack([2 * jt + orb, 2 * j, 2 * jt + orb])
    return jnp.diag(d)


def angular_momentum(p: VehicleParams, gyro: jnp.ndarray, wheel_rate: jnp.ndarray) -> jnp.ndarray:
    """Total angular momentum about the CoM in body axes: H = I_sys gamma + J (w_l + w_r) e_y.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        gyro: body rates gamma (..., 3) [rad/s].
        wheel_rate: (..., 2) = (omega_left, omega_right) relative to the body [rad/s].

    Returns:
        H (..., 3) [kg m^2/s].
    """
    spin = p.wheel_spin_inertia * (wheel_rate[..., 0] + wheel_rate[..., 1])
    h = jnp.einsum("ij,...j->...i", system_inertia(p), gyro)
    return h + jnp.stack([jnp.zeros_like(spin), spin, jnp.zeros_like(spin)], axis=-1)
