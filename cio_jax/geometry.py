"""Rotations, quaternions, gravity and hover speed: the one home for the
geometry every part of cio_jax uses (docs/architecture.md, "Frames and units").

Conventions
-----------
* Quaternions are unit ``(w, x, y, z)`` (scalar first, as MuJoCo and our HDF5
  schema store them) and rotate body vectors into the world: ``v_w = R(q) v_b``.
  ROS messages and some CSV exports store ``(x, y, z, w)``:
  :func:`quat_xyzw_to_wxyz` / :func:`quat_wxyz_to_xyzw` convert.
* Euler angles are ZYX (roll, pitch, yaw) as tf2's ``setRPY``:
  ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
* Gravity is ``(0, 0, -GRAVITY)`` in the world frame (z up); an accelerometer at
  rest reads ``+GRAVITY`` on body z.

Every function takes any leading (batch) axes and works on NumPy arrays (it
returns NumPy, float64 stays float64: the importers and the scenario builders
run outside JAX) or on JAX arrays and tracers (it returns JAX, so it can be
jitted, vmapped and differentiated).
"""
from __future__ import annotations

import numpy as np

import jax
import jax.numpy as jnp

GRAVITY = 9.81  # [m/s^2], world -z: the only literal g in cio_jax

__all__ = [
    "GRAVITY", "quat_to_rot", "rot_to_quat", "quat_mul", "quat_conj", "quat_rotate", "quat_z_to",
    "quat_xyzw_to_wxyz", "quat_wxyz_to_xyzw", "quat_from_axis_angle", "quat_to_axis_angle", "rotz", "yaw_from_quat",
    "rpy_from_quat", "quat_from_rpy", "hover_speed",
]


def _xp(*xs):
    """jax.numpy if any argument is a JAX array or tracer, else numpy."""
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def _arr(xp, x):
    return x if xp is jnp else np.asarray(x, dtype=float)


def quat_to_rot(q):
    """The world-from-body rotation matrix of a unit quaternion.

    Args:
        q: unit quaternions (..., 4) (w, x, y, z).

    Returns:
        (..., 3, 3).
    """
    xp = _xp(q)
    q = _arr(xp, q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rot_to_quat(R):
    """The unit quaternion of rotation matrices (Shepperd's method: the
    best-conditioned of four candidates).

    The sign is whatever the chosen candidate gives; callers that need w >= 0 or a
    continuous sign fix it themselves.

    Args:
        R: rotation matrices (..., 3, 3).

    Returns:
        (..., 4) (w, x, y, z).
    """
    xp = _xp(R)
    m = _arr(xp, R)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = xp.stack([
        xp.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        xp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0],
                  m[..., 0, 2] + m[..., 2, 0]], -1),
        xp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr,
                  m[..., 1, 2] + m[..., 2, 1]], -1),
        xp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                  1 + 2 * m[..., 2, 2] - tr], -1),
    ], -2)                                                       # (..., 4, 4)
    diag = xp.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    k = xp.argmax(diag, axis=-1)
    q = xp.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    return q / xp.linalg.norm(q, axis=-1, keepdims=True)


def quat_mul(p, q):
    """The Hamilton product p ⊗ q.

    Args:
        p: quaternions (..., 4) (w, x, y, z).
        q: quaternions (..., 4) (w, x, y, z).

    Returns:
        (..., 4).
    """
    xp = _xp(p, q)
    p, q = _arr(xp, p), _arr(xp, q)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def quat_conj(q):
    """The conjugate (the inverse of a unit quaternion).

    Args:
        q: unit quaternions (..., 4) (w, x, y, z).

    Returns:
        (..., 4).
    """
    xp = _xp(q)
    q = _arr(xp, q)
    return xp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quat_rotate(q, v):
    """R(q) v: body vectors into the world.

    Args:
        q: unit quaternions (..., 4) (w, x, y, z).
        v: vectors (..., 3).

    Returns:
        (..., 3).
    """
    xp = _xp(q, v)
    q, v = _arr(xp, q), _arr(xp, v)
    return xp.einsum("...ij,...j->...i", quat_to_rot(q), v)


def quat_from_axis_angle(rotvec):
    """The quaternion of rotation vectors (axis × angle); exact at zero.

    Args:
        rotvec: rotation vectors (..., 3) [rad].

    Returns:
        (..., 4) (w, x, y, z).
    """
    xp = _xp(rotvec)
    r = _arr(xp, rotvec)
    ang2 = xp.sum(r * r, axis=-1, keepdims=True)
    safe = xp.where(ang2 > 0, ang2, 1.0)
    ang = xp.sqrt(safe)
    s = xp.where(ang2 > 0, xp.sin(0.5 * ang) / ang, 0.5 - ang2 / 48.0)
    c = xp.where(ang2 > 0, xp.cos(0.5 * ang), 1.0 - ang2 / 8.0)
    return xp.concatenate([c, s * r], axis=-1)


def quat_to_axis_angle(q):
    """The rotation vectors (axis × angle, angle in [0, π]) of unit quaternions;
    q and -q give the same vector.  Smooth through zero rotation.

    Args:
        q: unit quaternions (..., 4) (w, x, y, z).

    Returns:
        (..., 3) [rad].
    """
    xp = _xp(q)
    q = _arr(xp, q)
    q = q * xp.where(q[..., :1] < 0, -1.0, 1.0)
    v = q[..., 1:]
    s2 = xp.sum(v * v, axis=-1, keepdims=True)
    s = xp.sqrt(xp.where(s2 > 0, s2, 1.0))
    ang = 2.0 * xp.arctan2(s, q[..., :1])
    k = xp.where(s2 > 1e-24, ang / s, 2.0 / xp.maximum(q[..., :1], 1e-30))
    return k * v


def quat_z_to(n):
    """The quaternion rotating +z onto directions ``n``; -z maps to a half turn about x.

    Args:
        n: directions (..., 3) (need not be unit).

    Returns:
        (..., 4) (w, x, y, z).
    """
    xp = _xp(n)
    n = _arr(xp, n)
    n = n / xp.linalg.norm(n, axis=-1, keepdims=True)
    z = xp.asarray([0.0, 0.0, 1.0], dtype=n.dtype)
    axis = xp.cross(xp.broadcast_to(z, n.shape), n)
    s = xp.linalg.norm(axis, axis=-1, keepdims=True)
    c = n[..., 2:3]
    ang = xp.arctan2(s, c)
    axis = xp.where(s > 1e-12, axis / xp.maximum(s, 1e-12), xp.broadcast_to(xp.asarray([1.0, 0.0, 0.0], dtype=n.dtype), n.shape))
    return xp.concatenate([xp.cos(ang / 2), xp.sin(ang / 2) * axis], axis=-1)


def quat_xyzw_to_wxyz(q):
    """(x, y, z, w) (ROS) -> (w, x, y, z) (ours).

    Args:
        q: quaternions (..., 4) (x, y, z, w).

    Returns:
        (..., 4) (w, x, y, z).
    """
    return q[..., [3, 0, 1, 2]]


def quat_wxyz_to_xyzw(q):
    """(w, x, y, z) (ours) -> (x, y, z, w) (ROS).

    Args:
        q: quaternions (..., 4) (w, x, y, z).

    Returns:
        (..., 4) (x, y, z, w).
    """
    return q[..., [1, 2, 3, 0]]


def rotz(yaw, v):
    """Rotate vectors by ``yaw`` about world z.

    Args:
        yaw: angles (...) [rad].
        v: vectors (..., 3).

    Returns:
        (..., 3).
    """
    xp = _xp(yaw, v)
    yaw, v = _arr(xp, yaw), _arr(xp, v)
    c, s = xp.cos(yaw), xp.sin(yaw)
    return xp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def yaw_from_quat(q):
    """The ZYX yaw of quaternions.

    Args:
        q: unit quaternions (..., 4) (w, x, y, z).

    Returns:
        (...) [rad].
    """
    xp = _xp(q)
    q = _arr(xp, q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def rpy_from_quat(q):
    """The ZYX Euler angles (roll, pitch, yaw) of world-from-body quaternions.
    Pitch is clipped to ±π/2 (gimbal lock, as robot_localization's tf2).

    Args:
        q: unit quaternions (..., 4) (w, x, y, z).

    Returns:
        (..., 3) [rad].
    """
    xp = _xp(q)
    q = _arr(xp, q)
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = xp.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = xp.arcsin(xp.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = xp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return xp.stack([roll, pitch, yaw], axis=-1)


def quat_from_rpy(rpy):
    """The quaternion of ZYX Euler angles.

    Args:
        rpy: (roll, pitch, yaw) (..., 3) [rad].

    Returns:
        (..., 4) (w, x, y, z).
    """
    xp = _xp(rpy)
    rpy = _arr(xp, rpy)
    hr, hp, hy = rpy[..., 0] / 2, rpy[..., 1] / 2, rpy[..., 2] / 2
    cr, sr, cp, sp, cy, sy = xp.cos(hr), xp.sin(hr), xp.cos(hp), xp.sin(hp), xp.cos(hy), xp.sin(hy)
    return xp.stack([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=-1)


def hover_speed(total_mass, c_t, n_lift):
    """The rotor speed at which ``n_lift`` equal rotors carry m g through T = C_T n².

    Args:
        total_mass: m [kg].
        c_t: C_T [N/(rev/s)^2].
        n_lift: the sum of the rotors' thrust-axis z components (the rotor count when
            all point up).

    Returns:
        The speed [rev/s]: a float for Python floats, an array for arrays.
    """
    return (total_mass * GRAVITY / (c_t * n_lift)) ** 0.5
