"""Multibody dynamics of body + two wheels (paper eqs. (3a)-(3c), (4a)-(4b)).

Frames: body x forward, y left along the shaft, z up, origin at the system CoM.
Wheels (index 0 = left at +L, 1 = right at -L) turn about body y; omega_i is the
wheel rate relative to the body.  Quaternions are (w, x, y, z), world-from-body.

Equations (body frame):

    m_t (v' + gamma x v) = f_in + f_e + m_t R^T g                     (3a)
    H = I_sys gamma + J (w_l + w_r) e_y
    H' + gamma x H = M_in + M_e                                        (3b, exact)
    J (gamma_y' + w_i') = M_we,i - b w_i                                (3c)
    M_e = sum_i p_i x f_i,   M_we,i = [(p_i - c_i) x f_i]_y             (4a, 4b)

The paper's (3b) drops gamma x (J (w_l + w_r) e_y), the wheel-spin gyroscopic term;
it is kept here (``gyroscopic_wheel_term`` gives its size).  Rotor inertia is not
modelled (rotors are force/torque sources), as in the paper.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.geometry import quat_to_rot
from cio_jax.model.params import VehicleParams, angular_momentum, system_inertia
from cio_jax.model.rotors import GRAVITY

GRAVITY_WORLD = (0.0, 0.0, -GRAVITY)


def wheel_centres(p: VehicleParams) -> jnp.ndarray:
    """The wheel centres in the body frame: left (0, +L, 0), right (0, -L, 0).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).

    Returns:
        (2, 3) [m].
    """
    z = jnp.zeros_like(p.half_shaft)
    return jnp.stack([jnp.stack([z, p.half_shaft, z]), jnp.stack([z, -p.half_shaft, z])])


class WheelContactWrench(NamedTuple):
    """The external wrench of wheel contacts: ``force`` (..., 3) on the vehicle and
    ``moment`` (..., 3) about the CoM (paper eq. (4a), generalised to 3-D points), body
    frame, and ``wheel_torque`` (..., 2) about each axle (paper eq. (4b)).
    """
    force: jnp.ndarray        # (..., 3) total external force on the vehicle, body frame
    moment: jnp.ndarray       # (..., 3) about the CoM (4a, generalised to 3-D points)
    wheel_torque: jnp.ndarray  # (..., 2) about each axle (4b)


def wheel_contact_wrench(p: VehicleParams, f_wheel: jnp.ndarray, p_wheel: jnp.ndarray) -> WheelContactWrench:
    """The external wrench of contact forces on the left/right wheels.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        f_wheel: contact forces (..., 2, 3) [N], body frame.
        p_wheel: their points of application (..., 2, 3) [m], body frame, from the CoM.

    Returns:
        The ``WheelContactWrench``.
    """
    f = jnp.sum(f_wheel, axis=-2)
    m = jnp.sum(jnp.cross(p_wheel, f_wheel), axis=-2)
    rel = p_wheel - jnp.broadcast_to(wheel_centres(p), p_wheel.shape)
    # y-component of rel x f: r_z f_x - r_x f_z   (4b)
    tw = rel[..., 2] * f_wheel[..., 0] - rel[..., 0] * f_wheel[..., 2]
    return WheelContactWrench(f, m, tw)


class Accelerations(NamedTuple):
    """The forward dynamics' output: ``linear`` v' (..., 3) (body-frame derivative of
    the body velocity), ``angular`` gamma' (..., 3), ``wheel`` omega' (..., 2) (relative
    wheel accelerations) and ``specific_force`` (f_in + f_e)/m_t (..., 3), what an
    accelerometer at the CoM reads.
    """
    linear: jnp.ndarray       # v' (..., 3), body-frame derivative of the body velocity
    angular: jnp.ndarray      # gamma' (..., 3)
    wheel: jnp.ndarray        # omega' (..., 2), relative wheel accelerations
    specific_force: jnp.ndarray  # (f_in + f_e)/m_t (..., 3): what an accelerometer at the CoM reads


def accelerations(
    p: VehicleParams,
    quat: jnp.ndarray,
    vel: jnp.ndarray,
    gyro: jnp.ndarray,
    wheel_rate: jnp.ndarray,
    f_in: jnp.ndarray,
    m_in: jnp.ndarray,
    f_e: jnp.ndarray,
    m_e: jnp.ndarray,
    wheel_torque: jnp.ndarray,
    wheel_gyroscopic: bool = True,
) -> Accelerations:
    """Forward dynamics (paper eqs. (3a)-(3c)); every vector in the body frame.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        quat: attitude (..., 4), world-from-body (w, x, y, z).
        vel: body velocity (..., 3) [m/s].
        gyro: body rates (..., 3) [rad/s].
        wheel_rate: wheel rates (..., 2) relative to the body [rad/s].
        f_in: rotor force (..., 3) [N].
        m_in: rotor moment (..., 3) [N m].
        f_e: external (contact) force (..., 3) [N].
        m_e: external moment about the CoM (..., 3) [N m].
        wheel_torque: external torque about each axle (..., 2) [N m].
        wheel_gyroscopic: False drops gamma x (J (w_l + w_r) e_y), as the paper's
            (3b) does (to measure what that costs).

    Returns:
        The ``Accelerations``.
    """
    R = quat_to_rot(quat)
    g_body = jnp.einsum("...ji,j->...i", R, jnp.asarray(GRAVITY_WORLD, dtype=vel.dtype))
    a_spec = (f_in + f_e) / p.total_mass
    vdot = a_spec + g_body - jnp.cross(gyro, vel)

    H = angular_momentum(p, gyro, wheel_rate)
    if not wheel_gyroscopic:
        H = jnp.einsum("ij,...j->...i", system_inertia(p), gyro)
    rhs = m_in + m_e - jnp.cross(gyro, H)
    tau_w = wheel_torque - p.bearing_damping * wheel_rate            # on each wheel (..., 2)
    isys = jnp.diagonal(system_inertia(p))
    j = p.wheel_spin_inertia
    # Substituting (3c) into the y row of (3b): the wheels' spin-up reacts on the body.
    gdot_x = rhs[..., 0] / isys[0]
    gdot_y = (rhs[..., 1] - jnp.sum(tau_w, axis=-1)) / (isys[1] - 2.0 * j)
    gdot_z = rhs[..., 2] / isys[2]
    gdot = jnp.stack([gdot_x, gdot_y, gdot_z], axis=-1)
    wdot = tau_w / j - gdot_y[..., None]
    return Accelerations(vdot, gdot, wdot, a_spec)


def gyroscopic_wheel_term(p: VehicleParams, gyro: jnp.ndarray, wheel_rate: jnp.ndarray) -> jnp.ndarray:
    """gamma x (J (w_l + w_r) e_y): the term the paper's (3b) drops.

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        gyro: body rates (..., 3) [rad/s].
        wheel_rate: wheel rates (..., 2) relative to the body [rad/s].

    Returns:
        (..., 3) [N m].
    """
    spin = p.wheel_spin_inertia * (wheel_rate[..., 0] + wheel_rate[..., 1])
    hw = jnp.stack([jnp.zeros_like(spin), spin, jnp.zeros_like(spin)], axis=-1)
    return jnp.cross(gyro, hw)


def rolling_kinematics(p: VehicleParams, wheel_rate: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Nonholonomic rolling model (paper eq. (6)): v_x = r/2 (w_r + w_l), v_y = 0,
    gamma_z = r/(2L) (w_r - w_l).

    Sign: with omega_i > 0 rolling the vehicle forward (docs/architecture.md, "Frames
    and units") and the left wheel at +y, a faster right wheel turns the vehicle left (+z).

    Args:
        p: the vehicle parameters (``VehicleConfig.params()``).
        wheel_rate: wheel rates (..., 2) relative to the body [rad/s].

    Returns:
        ``(v_x, gamma_z)`` in the rolling frame [m/s, rad/s].
    """
    wl, wr = wheel_rate[..., 0], wheel_rate[..., 1]
    return 0.5 * p.wheel_radius * (wr + wl), p.wheel_radius / (2.0 * p.half_shaft) * (wr - wl)
