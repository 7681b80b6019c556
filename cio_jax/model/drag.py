"""Aerodynamic drag of a multirotor: rotor drag and body drag.

Two terms, both in the body frame, functions of the air-relative velocity
(``v_air = v - wind``, body frame):

* **Rotor drag** (blade flapping and induced drag; Leishman, Macdonald, Beard and
  McLain, "Quadrotors and accelerometers: state estimation with an improved dynamic
  model", IEEE Control Systems Magazine 34(1), 2014).  Each rotor i with speed n_i
  and unit axis a_i, its hub moving through the air at u_i = v_air + omega x r_i,
  feels

      F_i = -k_r |n_i| (u_i - (u_i . a_i) a_i)

  (the component of the hub velocity perpendicular to the rotor axis).  ``k_r`` is
  the per-rotor coefficient [N s/m per rev/s], the form of the Gazebo / PX4 SITL
  motor model (``rotorDragCoefficient``, there per rad/s).  In hover with the body
  level and omega = 0 the specific force it produces is linear in velocity,

      a_xy = -mu v_xy,   mu = k_r sum_i |n_i| / m_t   [1/s]

  (PX4 EKF2's ``EKF2_MCOEF``).
* **Body drag** (bluff-body, quadratic): ``F = -1/2 rho (C_d A) |v_air| v_air``, with
  one ``C_d A`` per body axis [m^2] (PX4's ballistic coefficient is
  ``EKF2_BCOEF = m_t / (C_d A)``).

The accelerometer sees (F_rotor + F_body) / m_t in addition to thrust: this is what
makes body velocity observable from an IMU in flight.

Functions take ``VehicleParams`` (fields ``drag_rotor`` = k_r and ``drag_body`` =
1/2 rho C_d A per axis [kg/m]) and work on JAX or NumPy arrays with leading batch
axes.  A config without a ``[drag]`` table has both zero: no drag.
"""

from __future__ import annotations

import jax.numpy as jnp

from cio_jax.model.params import VehicleParams
from cio_jax.model.rotors import hover_speed


def _lead(x, ndim):
    """x with leading unit axes up to ``ndim`` dimensions (explicit broadcasting)."""
    x = jnp.asarray(x)
    return jnp.reshape(x, (1,) * (ndim - x.ndim) + x.shape)


def _perpendicular(u, axis):
    """The part of u (..., n, 3) perpendicular to the unit axes (n, 3)."""
    axis = _lead(axis, u.ndim)
    return u - jnp.sum(u * axis, axis=-1, keepdims=True) * axis


def _weighted(n, u_perp):
    """|n_i| u_perp_i with explicit broadcasting of the batch axes: (..., n, 3)."""
    nn = jnp.abs(jnp.asarray(n))[..., None]
    nd = max(nn.ndim, u_perp.ndim)
    return _lead(nn, nd) * _lead(u_perp, nd)


def _hub_velocity(p, v_air, omega):
    """Each hub's air-relative velocity (..., n, 3): v_air + omega x r_i."""
    u = jnp.asarray(v_air)[..., None, :]
    if omega is not None:
        w = jnp.asarray(omega)[..., None, :]
        r = _lead(p.rotor_pos, w.ndim)
        w, r = jnp.broadcast_arrays(w, r)
        u = u + jnp.cross(w, r)
    return u


def rotor_drag(p: VehicleParams, n, v_air, omega=None):
    """Rotor drag force on the body, summed over rotors (body frame, at the CoM).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        n: rotor speeds (..., n_rotors) [rev/s] (the sign is ignored).
        v_air: air-relative velocity of the CoM, body frame (..., 3) [m/s].
        omega: body angular rate (..., 3) [rad/s]; None: 0 (hub velocity = CoM velocity).

    Returns:
        The force (..., 3) [N].
    """
    u_perp = _perpendicular(_hub_velocity(p, v_air, omega), p.rotor_axis)
    return -p.drag_rotor * jnp.sum(_weighted(n, u_perp), axis=-2)


def rotor_drag_moment(p: VehicleParams, n, v_air, omega=None):
    """The moment of the rotor drag forces about the CoM (body frame).

    Each rotor's force acts at its hub r_i: M = sum_i r_i x F_i.  With the hubs in
    one plane through the CoM and equal speeds it vanishes; layer offsets (coaxial
    rotors) and unequal speeds give a small pitch/roll moment.

    Args:
        p: the vehicle parameters.
        n: rotor speeds (..., n_rotors) [rev/s].
        v_air: air-relative velocity of the CoM, body frame (..., 3) [m/s].
        omega: body angular rate (..., 3) [rad/s], or None.

    Returns:
        The moment (..., 3) [N m].
    """
    u_perp = _perpendicular(_hub_velocity(p, v_air, omega), p.rotor_axis)
    f_i = -p.drag_rotor * _weighted(n, u_perp)
    r, f_i = jnp.broadcast_arrays(_lead(p.rotor_pos, f_i.ndim), f_i)
    return jnp.sum(jnp.cross(r, f_i), axis=-2)


def body_drag(p: VehicleParams, v_air):
    """Quadratic body drag ``-1/2 rho (C_d A) |v_air| v_air`` (body frame).

    Args:
        p: the vehicle parameters.
        v_air: air-relative velocity, body frame (..., 3) [m/s].

    Returns:
        The force (..., 3) [N].
    """
    v_air = jnp.asarray(v_air)
    speed = jnp.sqrt(jnp.sum(v_air**2, axis=-1, keepdims=True))
    return -_lead(p.drag_body, v_air.ndim) * speed * v_air


def aero_force(p: VehicleParams, n, v_air, omega=None):
    """Rotor drag plus body drag (body frame, at the CoM) [N].

    Args:
        p: the vehicle parameters.
        n: rotor speeds (..., n_rotors) [rev/s].
        v_air: air-relative velocity, body frame (..., 3) [m/s].
        omega: body angular rate (..., 3) [rad/s], or None.

    Returns:
        The force (..., 3) [N].
    """
    return rotor_drag(p, n, v_air, omega) + body_drag(p, v_air)


def drag_specific_force(p: VehicleParams, n, v_air, omega=None):
    """What the drag adds to the accelerometer: ``aero_force / m_t`` [m/s^2].

    Args:
        p: the vehicle parameters.
        n: rotor speeds (..., n_rotors) [rev/s].
        v_air: air-relative velocity, body frame (..., 3) [m/s].
        omega: body angular rate (..., 3) [rad/s], or None.

    Returns:
        The specific force (..., 3) [m/s^2].
    """
    return aero_force(p, n, v_air, omega) / p.total_mass


def drag_mu(p: VehicleParams, n):
    """The linear drag coefficient ``mu = k_r sum_i |n_i| / m_t`` [1/s] at rotor speeds n.

    Args:
        p: the vehicle parameters.
        n: rotor speeds (..., n_rotors) [rev/s].

    Returns:
        mu (...,) [1/s]: the body x-y specific force is -mu v for rotors along body z.
    """
    return p.drag_rotor * jnp.sum(jnp.abs(jnp.asarray(n)), axis=-1) / p.total_mass


def hover_mu(p: VehicleParams):
    """mu at hover: every rotor at the speed that carries m_t g [1/s].

    Args:
        p: the vehicle parameters.

    Returns:
        mu (a scalar array) [1/s]; 0 without rotor drag.
    """
    n_rotors = p.rotor_axis.shape[0]
    return p.drag_rotor * n_rotors * hover_speed(p) / p.total_mass
