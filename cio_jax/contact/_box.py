"""The paper's rolling-mode contact-point check (section 4.2), as a wrench model.

Both wheels roll into a box of height h (15 cm) and push against its edge.  The
edge touches each rim at rho_b = (sqrt(r^2 - (r - h)^2), -(r - h)) from the wheel
centre (x forward, z up), i.e. r - h = 0.117 m below the axle.  Quasi-static, in
the rolling frame, per wheel (symmetric):

* box edge (frictionless): N along -rho_b / r (into the wheel);
* ground at (0, -r): normal G_z >= 0; its friction G_x balances the passive wheel's
  torque, r_z f_x - r_x f_z = 0 for both contacts together, so G_x = 0 when the
  box is frictionless;
* the rotors push with P forward (tilted thrust) and carry ``thrust_fraction`` of
  the weight: 2 N n_x + P = 0, 2 (N n_z + G_z) + f_in,z - m_t g = 0.

The IMU-based estimate (5a) measures the *sum* N n + G e_z on each wheel, and the
wheel torque (5c) reads zero, so the solver (9) returns the rim point on the
combined force's line through the centre: it is pulled towards the ground contact
(0, -r).  The contact point comes out lower on the wheel than the box edge, i.e.
the box height is under-estimated (biased low).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.contact._ground import ground_reaction, remove_ground_reaction
from cio_jax.contact._solver import ContactParams, solve_contact_points
from cio_jax.geometry import GRAVITY
from cio_jax.model import VehicleParams, wheel_centres, wheel_contact_wrench


class BoxResult(NamedTuple):
    """The box experiment's result: true and estimated depths and heights, their bias, the wrenches."""
    true_depth: jnp.ndarray    # r - h [m] (0.117 for the paper's box): edge below the axle
    est_depth: jnp.ndarray     # (2,) estimated depth below the axle, -rho_z [m]
    est_height: jnp.ndarray    # (2,) estimated contact height above the ground, r - est_depth [m]
    depth_bias: jnp.ndarray    # (2,) est_depth - true_depth [m]
    box_force: jnp.ndarray     # (3,) per-wheel box force
    ground_force: jnp.ndarray  # (3,) per-wheel ground force
    est_depth_no_ground: jnp.ndarray  # (2,) the same solve with the *true* ground reaction removed
    status: jnp.ndarray        # (2,) solver status
    est_depth_removed: jnp.ndarray = None   # (2,) with the *estimated* ground reaction removed (m g - lift)
    ground_sigma: jnp.ndarray = None        # (2,) 1-sigma of the estimated ground normal force [N]


def box_wrench(vehicle: VehicleParams, box_height=0.15, push=5.0, thrust_fraction=0.0):
    """The wrenches of the box experiment (paper section 4.2), per wheel, body = rolling
    frame (no pitch).

    Args:
        vehicle: the vehicle.
        box_height: the box edge's height above the ground [m].
        push: the rotors' total forward force [N].
        thrust_fraction: the rotors' lift as a fraction of the weight.

    Returns:
        (box force (3,), ground force (3,), box points (2, 3), ground points (2, 3)),
        forces per wheel, points in the body frame from the CoM.
    """
    r = vehicle.wheel_radius
    depth = r - box_height
    rho_b = jnp.stack([jnp.sqrt(r * r - depth * depth), 0.0 * r, -depth])
    n = -rho_b / r
    N = 0.5 * push / jnp.abs(n[0])
    g_z = jnp.maximum(0.5 * (1.0 - thrust_fraction) * vehicle.total_mass * GRAVITY - N * n[2], 0.0)
    f_box = N * n
    f_gnd = jnp.stack([0.0 * g_z, 0.0 * g_z, g_z])
    c = wheel_centres(vehicle)
    return f_box, f_gnd, c + rho_b[None, :], c + jnp.stack([0.0 * r, 0.0 * r, -r])[None, :]


def box_experiment(vehicle: VehicleParams, box_height=0.15, push=5.0, thrust_fraction=0.0,
                   params: ContactParams | None = None) -> BoxResult:
    """The estimated contact depth from the combined (box + ground) wrench, vs the truth.

    Args:
        vehicle: the vehicle.
        box_height: the box edge's height above the ground [m].
        push: the rotors' total forward force [N].
        thrust_fraction: the rotors' lift as a fraction of the weight.
        params: the solver's ``ContactParams`` (default ``contact_params()``).

    Returns:
        ``BoxResult``.
    """
    r = vehicle.wheel_radius
    f_box, f_gnd, p_box, p_gnd = box_wrench(vehicle, box_height, push, thrust_fraction)
    fw_b = jnp.stack([f_box, f_box])
    fw_g = jnp.stack([f_gnd, f_gnd])
    wb = wheel_contact_wrench(vehicle, fw_b, p_box)
    wg = wheel_contact_wrench(vehicle, fw_g, p_gnd)
    est = solve_contact_points(vehicle, wb.force + wg.force, wb.moment + wg.moment,
                               wb.wheel_torque + wg.wheel_torque, params)
    clean = solve_contact_points(vehicle, wb.force, wb.moment, wb.wheel_torque, params)
    depth = r - box_height
    est_depth = -(est.point[:, 2] - wheel_centres(vehicle)[:, 2])
    clean_depth = -(clean.point[:, 2] - wheel_centres(vehicle)[:, 2])
    # what an estimator can do: remove the ground reaction estimated from weight minus lift
    f_in_z = thrust_fraction * vehicle.total_mass * GRAVITY
    f_in = jnp.stack([push, 0.0 * push, f_in_z])
    gr = ground_reaction(vehicle, jnp.stack([1.0 + 0.0 * r, 0.0 * r]), f_in)
    f_c, m_c, w_c = remove_ground_reaction(vehicle, wb.force + wg.force, wb.moment + wg.moment,
                                           wb.wheel_torque + wg.wheel_torque, gr)
    rem = solve_contact_points(vehicle, f_c, m_c, w_c, params)
    rem_depth = -(rem.point[:, 2] - wheel_centres(vehicle)[:, 2])
    return BoxResult(depth, est_depth, r - est_depth, est_depth - depth, f_box, f_gnd, clean_depth, est.status,
                     rem_depth, gr.sigma)
