"""The ground reaction in rolling mode, estimated and removed before solving (9).

In rolling mode the IMU force (5a) is the *sum* of the collision and the ground
reaction.  The ground's point is known: the bottom of each rim, c_i − r e_z' (e_z'
the rolling frame's up axis, seen in the body through the pitch θ).  Its normal
force follows from the vertical balance, quasi-statically and with no vertical
collision force:

    G_1 + G_2 = m_t g − f_in · e_z'      (weight minus the rotors' lift)

split equally between the wheels (roll is not estimated in rolling mode).  The
ground's tangential force is the traction that spins the passive wheels (already
in (7a)'s effective mass) and the centripetal force (7b): it is not removed here.
Uncertainty per wheel: σ_G² = (σ_m g)²/4 + (σ_T f_in,z')²/4 with relative mass and
thrust errors σ_m = 2 % of m_t, σ_T = 5 % of the lift (C_T).

What it can and cannot do (docs/observers.md, "ground reaction removed"): the
removal is exact when the collision force has no vertical component (a push at hub
height, a wall contact through the axle).  A collision force with a vertical part
(the box edge below the axle pushes up on the rim) also unloads the ground, and
that part is indistinguishable from the ground's share in the measured sum: removing
m_t g − lift takes the collision's vertical part with it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.geometry import GRAVITY
from cio_jax.model import VehicleParams, wheel_centres

MASS_REL_SIGMA = 0.02
THRUST_REL_SIGMA = 0.05


class GroundReaction(NamedTuple):
    """The ground's reaction per wheel: normal force (2, 3), point (2, 3), 1-sigma (2,)."""
    force: jnp.ndarray   # (2, 3) per-wheel ground normal force, body frame [N]
    point: jnp.ndarray   # (2, 3) bottom of each rim, body frame from the CoM [m]
    sigma: jnp.ndarray   # (2,) 1-sigma of each wheel's normal force [N]


def ground_reaction(vehicle: VehicleParams, pitch_cs, f_in) -> GroundReaction:
    """Per-wheel ground normal force and point (body frame).

    Args:
        vehicle: the vehicle.
        pitch_cs: (cos, sin) of the body's pitch about y relative to the rolling frame
            (as the rolling observer reports it).
        f_in: the rotor force (3,), body frame [N].

    Returns:
        ``GroundReaction``: force (2, 3), point (2, 3), sigma (2,).
    """
    c, s = pitch_cs[0], pitch_cs[1]
    up = jnp.stack([-s, jnp.zeros_like(s), c])            # e_z' in the body (rolling_to_body of e_z)
    lift = jnp.dot(f_in, up)
    g_tot = jnp.maximum(vehicle.total_mass * GRAVITY - lift, 0.0)
    force = jnp.broadcast_to(0.5 * g_tot * up, (2, 3))
    point = wheel_centres(vehicle) - vehicle.wheel_radius * up[None, :]
    sig = 0.5 * jnp.sqrt((MASS_REL_SIGMA * vehicle.total_mass * GRAVITY) ** 2 + (THRUST_REL_SIGMA * lift) ** 2)
    return GroundReaction(force, point, jnp.broadcast_to(sig, (2,)))


def remove_ground_reaction(vehicle: VehicleParams, force, moment, wheel_torque, ground: GroundReaction):
    """The collision wrench: the estimated wrench minus the ground reaction's.  A normal
    force at the bottom of the rim has no torque about the axle, so the wheel torques
    are unchanged.

    Args:
        vehicle: the vehicle.
        force: the force estimate (3,).
        moment: the moment estimate about the CoM (3,).
        wheel_torque: the wheel-torque estimates (2,).
        ground: ``ground_reaction(...)``.

    Returns:
        (force, moment, wheel_torque) of the collision alone.
    """
    f = force - jnp.sum(ground.force, axis=0)
    m = moment - jnp.sum(jnp.cross(ground.point, ground.force), axis=0)
    return f, m, wheel_torque
