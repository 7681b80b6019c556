"""Contact points on the wheel rims from an estimated wrench (9).

Unknowns per element: the rim angle phi_i of each wheel's contact point,
p_i = c_i + r (cos phi_i, 0, sin phi_i) (c_i the wheel centre, phi from +x towards
+z), and the in-plane forces (f_x,i, f_z,i).  The lateral force goes to one wheel
(paper section 2.4: "the lateral collision occurs only on one side"): an obstacle
pushing towards +y touches the right wheel, towards -y the left one,
f_y,r = max(F_y, 0), f_y,l = min(F_y, 0).

Equations (4a, 4b, 9), weighted to newtons like W (8):
    sum_i f_i = F          (x, z rows; y holds by construction)
    sum_i p_i x f_i = M    (/L)
    [(p_i - c_i) x f_i]_y = M_we,i   (/r)
7 residuals, 6 unknowns: M_y = M_wl + M_wr is redundant, so a least-squares solve
averages the IMU and encoder evidence on it.

Solver: a closed-form start (split f_x by M_z, f_z by M_x ignoring the lateral
terms; then per wheel the rim point whose lever arm gives M_we,i: a line meets the
circle, take the branch where the force points into the wheel), then a fixed
number of Levenberg-Marquardt steps (jacfwd Jacobian, steps accepted only if they
lower the cost).  Branchless, vmapped, never NaN.  Status bits per wheel:

    NO_FORCE      1  in-plane force on that wheel below ``f_min``: point undefined
    OUTSIDE_RIM   2  |M_we,i| / |f_i| > r at the start: no rim point has that lever arm
                     (clipped to the tangent point)
    NOT_CONVERGED 4  the last accepted step still moved a point by more than ``tol_angle``
                     (all steps rejected = a local minimum of the least squares: converged)
    BAD_INPUT     8  non-finite input (outputs are zeros)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.model import VehicleParams, wheel_centres, wheel_contact_wrench

NO_FORCE = 1
OUTSIDE_RIM = 2
NOT_CONVERGED = 4
BAD_INPUT = 8


class ContactParams(NamedTuple):
    """The contact-point solver's traced parameters (``contact_params``)."""
    f_min: jnp.ndarray      # [N] below this in-plane force a wheel is "not in contact"
    damping: jnp.ndarray    # initial Levenberg-Marquardt damping (relative to diag(J^T J)); x10 on a rejected step, /3 on an accepted one
    tol_angle: jnp.ndarray  # [rad] convergence tolerance on the last angle step


def contact_params(f_min=0.5, damping=1e-3, tol_angle=1e-4, dtype=None) -> ContactParams:
    """The contact-point solver's parameters.

    Args:
        f_min: below this in-plane force [N] a wheel is "not in contact".
        damping: initial Levenberg-Marquardt damping (relative to diag(J^T J)).
        tol_angle: convergence tolerance on the last angle step [rad].
        dtype: float dtype (default JAX's default float).

    Returns:
        ``ContactParams``.
    """
    f = lambda x: jnp.asarray(x, dtype=dtype or jnp.result_type(float))
    return ContactParams(f(f_min), f(damping), f(tol_angle))


class ContactPoints(NamedTuple):
    """Contact points per wheel: point, rim angle, force, residual and status flags."""
    point: jnp.ndarray     # (2, 3) body frame, from the CoM (left, right)
    angle: jnp.ndarray     # (2,) phi_i [rad]
    force: jnp.ndarray     # (2, 3) per-wheel force, body frame
    residual: jnp.ndarray  # () RMS of the weighted residuals [N] (wrench inconsistency)
    status: jnp.ndarray    # (2,) int32 bit flags
    ok: jnp.ndarray        # (2,) bool: status == 0


def rim_points(vehicle: VehicleParams, angle):
    """Body-frame points on the rims.

    Args:
        vehicle: the vehicle.
        angle: rim angles (2,) [rad].

    Returns:
        (2, 3) points from the CoM.
    """
    r = vehicle.wheel_radius
    rel = jnp.stack([r * jnp.cos(angle), jnp.zeros_like(angle), r * jnp.sin(angle)], axis=-1)
    return wheel_centres(vehicle) + rel


def _lateral(fy):
    return jnp.minimum(fy, 0.0), jnp.maximum(fy, 0.0)   # left, right


def _unpack(z, fy):
    fyl, fyr = _lateral(fy)
    forces = jnp.stack([jnp.stack([z[2], fyl, z[3]]), jnp.stack([z[4], fyr, z[5]])])
    return z[:2], forces


def _residual(z, vp, f, m, tw):
    ang, forces = _unpack(z, f[1])
    w = wheel_contact_wrench(vp, forces, rim_points(vp, ang))
    return jnp.concatenate([(w.force - f)[jnp.array([0, 2])], (w.moment - m) / vp.half_shaft,
                            (w.wheel_torque - tw) / vp.wheel_radius])


def _start(vp, f, m, tw, cp: ContactParams, n_fixed: int = 4):
    """Closed-form start, refined by fixed-point passes on the lateral-force terms."""
    L, r = vp.half_shaft, vp.wheel_radius
    fy = jnp.stack(_lateral(f[1]))                                       # (2,) left, right
    rho = jnp.zeros((2, 2), f.dtype)                                     # (x, z) rel. to the centres

    def once(rho):
        # M_x = L (f_zl - f_zr) - sum r_z f_y ;  M_z = L (f_xr - f_xl) + sum r_x f_y
        mx = m[0] + jnp.sum(rho[:, 1] * fy)
        mz = m[2] - jnp.sum(rho[:, 0] * fy)
        fxl, fxr = 0.5 * (f[0] - mz / L), 0.5 * (f[0] + mz / L)
        fzl, fzr = 0.5 * (f[2] + mx / L), 0.5 * (f[2] - mx / L)
        fp = jnp.stack([jnp.stack([fxl, fzl]), jnp.stack([fxr, fzr])])  # (2, 2) in-plane (x, z)
        mag = jnp.sqrt(jnp.sum(fp * fp, axis=-1))
        has = mag > cp.f_min
        safe = jnp.where(has, mag, 1.0)
        fhat = fp / safe[:, None]
        u = jnp.stack([-fhat[:, 1], fhat[:, 0]], axis=-1)                # tau = F (rho . u)
        d = tw / safe
        outside = has & (jnp.abs(d) > r)
        d = jnp.clip(d, -r, r)
        s = jnp.sqrt(jnp.maximum(r * r - d * d, 0.0))
        rho_new = d[:, None] * u - s[:, None] * fhat                     # force points into the wheel
        rho_new = jnp.where(has[:, None], rho_new, jnp.stack([0.0 * r, -r])[None, :])
        return rho_new, (fp, has, outside)

    for _ in range(n_fixed):
        rho, (fp, has, outside) = once(rho)
    ang = jnp.arctan2(rho[:, 1], rho[:, 0])
    z = jnp.stack([ang[0], ang[1], fp[0, 0], fp[0, 1], fp[1, 0], fp[1, 1]])
    return z, has, outside


def solve_contact_points(vehicle: VehicleParams, force, moment, wheel_torque, params: ContactParams | None = None,
                         n_iter: int = 8) -> ContactPoints:
    """Contact points (9) for one wrench estimate, body frame.

    Args:
        vehicle: the vehicle.
        force: force estimate (3,).
        moment: moment estimate about the CoM (3,).
        wheel_torque: wheel-torque estimates (2,).
        params: ``ContactParams`` (default ``contact_params()``).
        n_iter: Levenberg-Marquardt iterations (static).

    Returns:
        ``ContactPoints`` with per-wheel status flags (never NaN).  For batches,
        ``solve_contact_points_batch``.
    """
    vp = vehicle
    cp = contact_params(dtype=jnp.asarray(force).dtype) if params is None else params
    finite = jnp.all(jnp.isfinite(force)) & jnp.all(jnp.isfinite(moment)) & jnp.all(jnp.isfinite(wheel_torque))
    f = jnp.where(finite, force, 0.0)
    m = jnp.where(finite, moment, 0.0)
    tw = jnp.where(finite, wheel_torque, 0.0)

    z0, has, outside = _start(vp, f, m, tw, cp)
    res = lambda z: _residual(z, vp, f, m, tw)
    jac = jax.jacfwd(res)
    eye = jnp.eye(6, dtype=z0.dtype)

    def lm(carry, _):
        z, cost, last, lam = carry
        rr = res(z)
        J = jac(z)
        A = J.T @ J
        A = A + lam * jnp.diag(jnp.diag(A)) + 1e-9 * (1.0 + jnp.trace(A)) * eye
        dz = -jnp.linalg.solve(A, J.T @ rr)
        dz = jnp.where(jnp.all(jnp.isfinite(dz)), dz, 0.0)
        zn = z + dz
        rn = res(zn)
        cn = jnp.sum(rn * rn)
        better = jnp.isfinite(cn) & (cn <= cost)
        z = jnp.where(better, zn, z)
        step = jnp.where(better, jnp.max(jnp.abs(dz[:2])), last)
        lam = jnp.where(better, lam / 3.0, lam * 10.0)
        return (z, jnp.where(better, cn, cost), step, lam), None

    r0 = res(z0)
    init = (z0, jnp.sum(r0 * r0), jnp.zeros((), z0.dtype), cp.damping)
    (z, cost, last, _), _ = jax.lax.scan(lm, init, None, length=n_iter)
    ang, forces = _unpack(z, f[1])
    ang = jnp.arctan2(jnp.sin(ang), jnp.cos(ang))
    # A wheel without force has an undefined point: report its start value, flag it.
    pts = rim_points(vp, ang)
    not_conv = has & (last > cp.tol_angle)
    status = (jnp.where(has, 0, NO_FORCE) | jnp.where(outside, OUTSIDE_RIM, 0)
              | jnp.where(not_conv, NOT_CONVERGED, 0) | jnp.where(finite, 0, BAD_INPUT)).astype(jnp.int32)
    zero = lambda x: jnp.where(finite, x, jnp.zeros_like(x))
    rms = jnp.sqrt(cost / 7.0)
    return ContactPoints(zero(pts), zero(ang), zero(forces), zero(rms), status, status == 0)


def solve_contact_points_batch(vehicle: VehicleParams, force, moment, wheel_torque,
                               params: ContactParams | None = None, n_iter: int = 8) -> ContactPoints:
    """``solve_contact_points`` over any leading shape.

    Args:
        vehicle: the vehicle.
        force: (..., 3).
        moment: (..., 3).
        wheel_torque: (..., 2).
        params: ``ContactParams`` (default ``contact_params()``).
        n_iter: Levenberg-Marquardt iterations (static).

    Returns:
        ``ContactPoints`` (..., ...).
    """
    lead = force.shape[:-1]
    fl = lambda x, k: x.reshape((-1,) + x.shape[len(lead):]) if k else x
    out = jax.vmap(lambda f, m, t: solve_contact_points(vehicle, f, m, t, params, n_iter))(
        fl(force, 1), fl(moment, 1), fl(wheel_torque, 1))
    return jax.tree_util.tree_map(lambda x: x.reshape(lead + x.shape[1:]), out)
