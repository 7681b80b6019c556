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
from cio_jax.geometry import GRAVITY  # [m/s^2], world -z (SPEC section 2)
from cio_jax.model.params import VehicleParams

MIXER_ROWS = (2, 3, 4, 5)  # f_z, M_x, M_y, M_z


def thrust(p: VehicleParams, n: jnp.ndarray) -> jnp.ndarray:
    """T_i = C_T n_i^2 [N] (1a); n in rev/s."""
    return p.c_t * n**2


def drag_torque(p: VehicleParams, n: jnp.ndarray) -> jnp.ndarray:
    """Q_i = C_Q n_i^2 [N m] (1b)."""
    return p.c_q * n**2


def mixer_matrix(p: VehicleParams) -> jnp.ndarray:
    """Full 6 x n wrench-per-n^2 matrix (body frame, about the CoM)."""
    f = p.c_t * p.rotor_axis                                    # (n, 3)
    m = p.c_t * jnp.cross(p.rotor_pos, p.rotor_axis) - (p.c_q * p.rotor_spin)[:, None] * p.rotor_axis
    return jnp.concatenate([f, m], axis=-1).T                   # (6, n)


def mixer4(p: VehicleParams) -> jnp.ndarray:
    """The paper's 4 x n mixer C: (f_z, M_x, M_y, M_z) = C n^2  (eq. 2, with arms)."""
    return mixer_matrix(p)[jnp.array(MIXER_ROWS)]


def input_wrench(p: VehicleParams, n: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(f_in, M_in), each (..., 3), body frame, from rotor speeds n (..., n_rotors)."""
    w = jnp.einsum("ij,...j->...i", mixer_matrix(p), n**2)
    return w[..., :3], w[..., 3:]


class Allocation(NamedTuple):
    speed: jnp.ndarray       # (..., n) rotor speeds [rev/s]
    saturated: jnp.ndarray   # (...,) bool: n^2 clipped at 0 or n at n_max
    achieved: jnp.ndarray    # (..., 4) the wrench the clipped speeds produce


def allocate(p: VehicleParams, wrench4: jnp.ndarray) -> Allocation:
    """Desired (f_z, M_x, M_y, M_z) -> rotor speeds by the pseudo-inverse.

    n^2 = pinv(C) w, then clipped to [0, n_max^2].  ``saturated`` says whether the
    clipping changed anything; ``achieved`` is the wrench actually produced.
    """
    c = mixer4(p)
    n2 = jnp.einsum("ij,...j->...i", jnp.linalg.pinv(c), wrench4)
    hi = p.max_rotor_speed**2
    n2c = jnp.clip(n2, 0.0, hi)
    sat = jnp.any((n2 < 0.0) | (n2 > hi), axis=-1)
    achieved = jnp.einsum("ij,...j->...i", c, n2c)
    return Allocation(jnp.sqrt(n2c), sat, achieved)


def pwm_to_thrust(p: VehicleParams, pwm: jnp.ndarray) -> jnp.ndarray:
    """Per-rotor thrust [N] from PWM [us], the config's quadratic, clipped at 0."""
    a, b, c = p.pwm_coeffs[0], p.pwm_coeffs[1], p.pwm_coeffs[2]
    return jnp.maximum(a * pwm**2 + b * pwm + c, 0.0)


def pwm_to_speed(p: VehicleParams, pwm: jnp.ndarray) -> jnp.ndarray:
    """Rotor speed [rev/s] equivalent to a PWM reading, through T = C_T n^2."""
    return jnp.sqrt(pwm_to_thrust(p, pwm) / p.c_t)


def hover_speed(p: VehicleParams) -> jnp.ndarray:
    """Rotor speed [rev/s] at which n equal rotors carry m_t g (thrust axes along z)."""
    return geometry.hover_speed(p.total_mass, p.c_t, jnp.sum(p.rotor_axis[:, 2]))
