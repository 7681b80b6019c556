"""Thrust model (1), mixer (2), allocation and the PWM map.

The mixer is derived from the rotor table (position, thrust axis, spin), so any
airframe works.  Each rotor i at p_i with unit thrust axis a_i and spin s_i produces,
per unit n_i^2,

    force  = C_T a_i
    moment = C_T p_i x a_i  -  s_i C_Q a_i

(a rotor spinning along +a_i drags the body the other way).  ``mixer_matrix`` is the
full 6 x n map (f_x, f_y, f_z, M_x, M_y, M_z) <- (n_1^2 ... n_n^2); ``MIXER_ROWS``
select the paper's 4 rows (f_z, M_x, M_y, M_z).  Unlike the paper's (2), the roll and
pitch rows carry the moment arm (y_i and -x_i, |x_i| = |y_i| = l/sqrt(2) for the X
layout): C_T alone is a force, not a moment.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from cio_jax import geometry
from cio_jax.geometry import GRAVITY  # [m/s^2], world -z
from cio_jax.model.params import VehicleParams

MIXER_ROWS = (2, 3, 4, 5)  # f_z, M_x, M_y, M_z


def thrust(p: VehicleParams, n: jnp.ndarray) -> jnp.ndarray:
    """Rotor thrusts T_i = C_T n_i^2 (paper eq. (1a)).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        n: rotor speeds (..., n_rotors) [rev/s].

    Returns:
        Thrusts (..., n_rotors) [N].
    """
    return p.c_t * n**2


def drag_torque(p: VehicleParams, n: jnp.ndarray) -> jnp.ndarray:
    """Rotor drag torques Q_i = C_Q n_i^2 (paper eq. (1b)).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        n: rotor speeds (..., n_rotors) [rev/s].

    Returns:
        Drag torques (..., n_rotors) [N m].
    """
    return p.c_q * n**2


def mixer_matrix(p: VehicleParams) -> jnp.ndarray:
    """The full wrench-per-n^2 matrix (body frame, about the CoM).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).

    Returns:
        (6, n_rotors): rows f_x, f_y, f_z, M_x, M_y, M_z per unit n_i^2.
    """
    f = p.c_t * p.rotor_axis                                    # (n, 3)
    m = p.c_t * jnp.cross(p.rotor_pos, p.rotor_axis) - (p.c_q * p.rotor_spin)[:, None] * p.rotor_axis
    return jnp.concatenate([f, m], axis=-1).T                   # (6, n)


def mixer4(p: VehicleParams) -> jnp.ndarray:
    """The paper's mixer C: (f_z, M_x, M_y, M_z) = C n^2 (paper eq. (2), with arms).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).

    Returns:
        (4, n_rotors).
    """
    return mixer_matrix(p)[jnp.array(MIXER_ROWS)]


def input_wrench(p: VehicleParams, n: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The rotors' force and moment on the body.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        n: rotor speeds (..., n_rotors) [rev/s].

    Returns:
        ``(f_in, M_in)``, each (..., 3), body frame, about the CoM [N, N m].
    """
    w = jnp.einsum("ij,...j->...i", mixer_matrix(p), n**2)
    return w[..., :3], w[..., 3:]


class Allocation(NamedTuple):
    """Rotor speeds allocated to a desired wrench: ``speed`` (..., n) [rev/s],
    ``saturated`` (...,) whether n^2 was clipped at 0 or n at n_max, and ``achieved``
    (..., 4) the wrench the clipped speeds produce.
    """
    speed: jnp.ndarray       # (..., n) rotor speeds [rev/s]
    saturated: jnp.ndarray   # (...,) bool: n^2 clipped at 0 or n at n_max
    achieved: jnp.ndarray    # (..., 4) the wrench the clipped speeds produce


def allocate(p: VehicleParams, wrench4: jnp.ndarray) -> Allocation:
    """Rotor speeds for a desired (f_z, M_x, M_y, M_z) by the pseudo-inverse of C.

    n^2 = pinv(C) w, then clipped to [0, n_max^2].

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        wrench4: desired (..., 4) wrench [N, N m].

    Returns:
        The ``Allocation`` (speeds, whether clipping changed anything, the wrench
        actually produced).
    """
    c = mixer4(p)
    n2 = jnp.einsum("ij,...j->...i", jnp.linalg.pinv(c), wrench4)
    hi = p.max_rotor_speed**2
    n2c = jnp.clip(n2, 0.0, hi)
    sat = jnp.any((n2 < 0.0) | (n2 > hi), axis=-1)
    achieved = jnp.einsum("ij,...j->...i", c, n2c)
    return Allocation(jnp.sqrt(n2c), sat, achieved)


def pwm_to_thrust(p: VehicleParams, pwm: jnp.ndarray) -> jnp.ndarray:
    """Per-rotor thrust from PWM, the config's quadratic, clipped at 0.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        pwm: PWM commands (..., n_rotors) [us].

    Returns:
        Thrusts (..., n_rotors) [N].
    """
    a, b, c = p.pwm_coeffs[0], p.pwm_coeffs[1], p.pwm_coeffs[2]
    return jnp.maximum(a * pwm**2 + b * pwm + c, 0.0)


def pwm_to_speed(p: VehicleParams, pwm: jnp.ndarray) -> jnp.ndarray:
    """The rotor speed equivalent to a PWM reading, through T = C_T n^2.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        pwm: PWM commands (..., n_rotors) [us].

    Returns:
        Rotor speeds (..., n_rotors) [rev/s].
    """
    return jnp.sqrt(pwm_to_thrust(p, pwm) / p.c_t)


def hover_speed(p: VehicleParams) -> jnp.ndarray:
    """The rotor speed at which n equal rotors carry m_t g (thrust axes along z).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).

    Returns:
        The speed [rev/s] (a scalar array).
    """
    return geometry.hover_speed(p.total_mass, p.c_t, jnp.sum(p.rotor_axis[:, 2]))
