"""robot_localization's 15-state omnidirectional motion model (docs/ekf.md).

State, in robot_localization's order (``filter_common.h``)::

    0  1  2   3     4      5    6   7   8   9       10       11     12  13  14
    x  y  z   roll  pitch  yaw  vx  vy  vz  vroll   vpitch   vyaw   ax  ay  az

Pose in the world frame, velocities and accelerations in the body frame.  Over a
step of ``dt`` (robot_localization's ``Ekf::predict``)::

    p   += R(rpy) (v dt + a dt²/2)          R = Rz(yaw) Ry(pitch) Rx(roll)
    rpy += E(roll, pitch) ω dt              Euler-angle kinematics (ZYX)
    v   += a dt                             motion="ros": no ω×v term, as robot_localization
    v   += (a − ω×v) dt                     motion="rigid": body-frame rigid-body kinematics
    ω, a unchanged                          angles wrapped to (-π, π]

``a`` is the body-frame linear acceleration Rᵀ p̈ (specific force plus Rᵀg).  A
velocity held in the rotating body frame changes as v̇ = Rᵀp̈ − ω×v: the
transport term robot_localization drops (harmless when wheel odometry or a
velocity sensor corrects v at every step, not for dead reckoning; docs/ekf.md).
The rigid step is explicit Euler like the rest of the model; its Jacobian adds
F[vel, vel] = I − [ω]× dt and F[vel, rate] = [v]× dt.

Optional extra states (``EkfConfig.bias``) follow index 15 (accelerometer bias
15–17, gyro bias 18–20): random walks, F = I on them; every function here leaves
rows beyond 15 unchanged, so the same code serves 15 and 21 states.

and P⁻ = F P Fᵀ + dt·Q (Q is a rate, as robot_localization scales it).

The Jacobian F = ∂f/∂x is I plus six 3×3 blocks; we never form it as a dense
15×15 product: ``predict_cov`` applies F to the row blocks of P directly.
The blocks were derived here from the product form of R:
``∂(R u)/∂roll = R (e_x × u)``, ``∂(R u)/∂pitch = Rz Ry (e_y × Rx u)``,
``∂(R u)/∂yaw = e_z × (R u)`` (tests check them against ``jax.jacfwd``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

# quat_from_rpy, rpy_from_quat: imported from here by navigation.closed_loop (to move to cio_jax.ekf)
from cio_jax.geometry import GRAVITY, quat_from_rpy, rpy_from_quat  # noqa: F401

N_STATE = 15
N_STATE_BIAS = 21
POS = slice(0, 3)
ATT = slice(3, 6)
VEL = slice(6, 9)
RATE = slice(9, 12)
ACC = slice(12, 15)
BACC = slice(15, 18)
BGYR = slice(18, 21)
I_POS, I_ATT, I_VEL, I_RATE, I_ACC, I_BACC, I_BGYR = 0, 3, 6, 9, 12, 15, 18
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz",
               "vroll", "vpitch", "vyaw", "ax", "ay", "az")
#: names of the 21-state filter with bias states (``EkfConfig.bias``)
STATE_NAMES_BIAS = STATE_NAMES + ("bax", "bay", "baz", "bgx", "bgy", "bgz")
MOTION_MODELS = ("ros", "rigid")


def _check_motion(motion):
    if motion not in MOTION_MODELS:
        raise ValueError(f"motion: expected one of {MOTION_MODELS}, got {motion!r}")

#: robot_localization's default process-noise diagonal (FilterBase constructor,
#: params/ekf.yaml), a rate: the filter adds dt·Q each prediction.
ROS_DEFAULT_Q_DIAG = np.array(
    [0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015]
)
#: robot_localization's default initial estimate covariance is 1e-9·I.
ROS_DEFAULT_P0_DIAG = 1e-9


def wrap_angle(a):
    """Wrap to [-π, π) (robot_localization's ``angles::normalize_angle`` up to the
    boundary point).  Differentiable almost everywhere.

    Args:
        a: angles [rad], any shape.

    Returns:
        The wrapped angles.
    """
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def buffered(fn, *args):
    """``fn(*args)``, computed once into buffers.

    XLA:CPU's loop fusion copies an elementwise producer into every element of the
    consumer that reads it: a rotation matrix built from six sines and cosines
    re-evaluates them for each of its nine entries (~4× the cost of the matrix,
    measured; docs/ekf.md, "Speed").  A conditional is a fusion boundary, so
    ``fn`` runs under a ``lax.cond`` whose two branches are both ``fn`` (the
    predicate, "the first element equals itself", only keeps XLA from folding it;
    under ``vmap`` it becomes a select of two equal values).
    """
    first = jnp.ravel(jax.tree_util.tree_leaves(args)[0])[0]
    return jax.lax.cond(first == first, fn, fn, *args)


def _sincos(a):
    return jnp.sin(a), jnp.cos(a)


def _trig(rpy):
    s, c = buffered(_sincos, rpy)
    return s[0], c[0], s[1], c[1], s[2], c[2]


def trig_rp(rpy):
    """sin, cos of roll and pitch, computed once (``buffered``)."""
    s, c = buffered(_sincos, rpy[:2])
    return s[0], c[0], s[1], c[1]


def _rot_trig(sr, cr, sp, cp, sy, cy):
    return jnp.stack([
        jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr]),
        jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr]),
        jnp.stack([-sp, cp * sr, cp * cr])])


def rot_from_rpy(rpy):
    """World-from-body rotation R = Rz(yaw) Ry(pitch) Rx(roll) (tf2 ``setRPY``),
    written out entry by entry.

    Args:
        rpy: roll, pitch, yaw [rad] laid out (3, *b).

    Returns:
        R laid out (3, 3, *b).
    """
    return _rot_trig(*_trig(rpy))


# Array layout.  Every function of the filter indexes matrices and vectors on
# their *leading* axes (vector (n, *b), matrix (m, n, *b)) and treats any trailing
# axes *b as a batch: the same code runs on one episode (no trailing axes, and
# under ``vmap``) and on a batch laid out episode-minor, where every operation is
# elementwise over a contiguous episode axis (the fast CPU layout: docs/ekf.md,
# "Speed").  Constants are broadcast with ``bcast``.

def trailing_batch(fn):
    """Run ``fn`` with numpy rank promotion allowed: a per-episode scalar (*b)
    broadcasting against a vector (n, *b) is this layout's intended broadcast
    (callers may set ``jax_numpy_rank_promotion='raise'`` for their own code)."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.numpy_rank_promotion("allow"):
            return fn(*args, **kwargs)
    return wrapped


def bcast(c, like_ndim_batch: int):
    """Append ``like_ndim_batch`` unit axes to a constant (matrix or vector)."""
    c = jnp.asarray(c)
    return jnp.reshape(c, c.shape + (1,) * like_ndim_batch)


def mT(A):
    """Transpose of the leading (matrix) axes."""
    return jnp.swapaxes(A, 0, 1)


def mv_small(A, v):
    """A @ v for a small (m, k, *b) matrix and (k, *b) vector, unrolled over k."""
    out = A[:, 0] * v[0]
    for k in range(1, A.shape[1]):
        out = out + A[:, k] * v[k]
    return out


def mm_small(A, B):
    """A @ B for (m, k, *b) by (k, n, *b), unrolled over the small k (≤ 3 here):
    k broadcast multiply-adds, fused by XLA into elementwise loops over the
    trailing batch axis.  (As ``sum(A[:, :, None] * B[None], 1)`` the products
    become reductions, which XLA:CPU hands to YNNPACK: ~3× slower here.)"""
    out = A[:, 0][:, None] * B[0][None]
    for k in range(1, A.shape[1]):
        out = out + A[:, k][:, None] * B[k][None]
    return out


def _euler_trig(sr, cr, sp, cp):
    cpi = 1.0 / cp
    tp = sp * cpi
    o, z = jnp.ones_like(sr), jnp.zeros_like(sr)
    return jnp.stack([jnp.stack([o, sr * tp, cr * tp]),
                      jnp.stack([z, cr, -sr]),
                      jnp.stack([z, sr * cpi, cr * cpi])])


def euler_rate_matrix(rpy):
    """E with d(rpy)/dt = E ω_body (ZYX Euler angles)."""
    return _euler_trig(*trig_rp(rpy))


@trailing_batch
def gravity_body_t(rpy, g=GRAVITY):
    """Rᵀ g for rpy laid out (3, *b) (the filter's layout); ``g`` the magnitude."""
    sr, cr, sp, cp = trig_rp(rpy)
    return g * jnp.stack([sp, -cp * sr, -cp * cr])


@trailing_batch
def gravity_body_quat_t(q, g):
    """Rᵀ(q) (0, 0, −g) for a quaternion (w, x, y, z) laid out (4, *b), from the
    rotation matrix's bottom row (R₂₀, R₂₁, R₂₂) of the normalised quaternion
    (no Euler angles in between: the node's path, tf2 ``setRotation``)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return -g * jnp.stack([s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)])


def gravity_body(rpy):
    """Rᵀ g: gravity in the body frame, g (sin p, −cos p sin r, −cos p cos r).

    The accelerometer's specific force f gives the linear acceleration a = f + Rᵀg.

    Args:
        rpy: (..., 3) roll, pitch, yaw [rad].

    Returns:
        (..., 3) [m/s²].
    """
    rpy = jnp.asarray(rpy)
    return jnp.moveaxis(gravity_body_t(jnp.moveaxis(rpy, -1, 0)), 0, -1)


def cross(u, v):
    """u × v for vectors laid out (3, *b)."""
    return jnp.stack([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def skew(u):
    """[u]×, (3, 3, *b), with [u]× v = u × v."""
    z = jnp.zeros_like(u[0])
    return jnp.stack([jnp.stack([z, -u[2], u[1]]),
                      jnp.stack([u[2], z, -u[0]]),
                      jnp.stack([-u[1], u[0], z])])


@trailing_batch
def transition(x, dt, motion: str = "ros"):
    """x⁺ = f(x, dt), angles wrapped (module doc).

    Args:
        x: the state (n, *b), n = 15 or 21 (bias rows unchanged).
        dt: the step [s], () or (*b).
        motion: ``"ros"`` (robot_localization: v̇ = a) or ``"rigid"`` (v̇ = a − ω×v).

    Returns:
        The predicted state, shaped as ``x``.
    """
    _check_motion(motion)
    rpy, v, w, a = x[ATT], x[VEL], x[RATE], x[ACC]
    R = rot_from_rpy(rpy)
    E = euler_rate_matrix(rpy)
    pos = x[POS] + mv_small(R, v * dt + a * (0.5 * dt * dt))
    att = wrap_angle(rpy + mv_small(E, w) * dt)
    vdot = a if motion == "ros" else a - cross(w, v)
    return jnp.concatenate([pos, att, v + vdot * dt, w, a, x[N_STATE:]])


@trailing_batch
def transition_blocks(x, dt, motion: str = "ros"):
    """The non-identity 3×3 blocks of F = ∂f/∂x and the rotation/Euler matrices.

    Returns ``(J_pa, R, J_aa, E, J_vv, J_vw)`` with F[pos, att] = J_pa,
    F[pos, vel] = R dt, F[pos, acc] = R dt²/2, F[att, att] = J_aa (includes the
    identity), F[att, rate] = E dt, F[vel, acc] = I dt, and for ``motion="rigid"``
    F[vel, vel] = J_vv = I − [ω]× dt, F[vel, rate] = J_vw = [v]× dt
    (∂(−ω×v)/∂ω = ∂(v×ω)/∂ω = [v]×); both ``None`` for ``"ros"`` (F[vel, vel] = I).
    """
    _check_motion(motion)
    rpy, v, w, a = x[ATT], x[VEL], x[RATE], x[ACC]
    sr, cr, sp, cp, sy, cy = _trig(rpy)
    R = _rot_trig(sr, cr, sp, cp, sy, cy)
    u = v * dt + a * (0.5 * dt * dt)
    zero = jnp.zeros_like(sr)
    # ∂(R u)/∂roll = R (e_x × u), e_x × u = (0, −u_z, u_y)
    d_roll = mv_small(R, jnp.stack([zero, -u[2], u[1]]))
    # ∂(R u)/∂pitch = Rz Ry (e_y × Rx u), Rx u = (u_x, ·, sr u_y + cr u_z),
    # e_y × (Rx u) = ((Rx u)_z, 0, −u_x)
    rxu_z = sr * u[1] + cr * u[2]
    ey_x = jnp.stack([rxu_z, zero, -u[0]])
    RzRy = jnp.stack([jnp.stack([cy * cp, -sy, cy * sp]),
                      jnp.stack([sy * cp, cy, sy * sp]),
                      jnp.stack([-sp, zero, cp])])
    d_pitch = mv_small(RzRy, ey_x)
    # ∂(R u)/∂yaw = e_z × (R u) = (−(Ru)_y, (Ru)_x, 0)
    Ru = mv_small(R, u)
    d_yaw = jnp.stack([-Ru[1], Ru[0], zero])
    J_pa = jnp.stack([d_roll, d_pitch, d_yaw], axis=1)

    cpi = 1.0 / cp
    tp = sp * cpi
    wp, wy = w[1], w[2]
    s_term = sr * wp + cr * wy          # (sr wp + cr wy)
    c_term = cr * wp - sr * wy          # ∂ s_term / ∂ roll
    # ∂(E ω)/∂roll, ∂(E ω)/∂pitch (yaw does not enter E)
    dr = jnp.stack([tp * c_term, -sr * wp - cr * wy, cpi * c_term])
    dp = jnp.stack([cpi * cpi * s_term, jnp.zeros_like(s_term), tp * cpi * s_term])
    zero3 = jnp.zeros_like(dr)
    eye3 = bcast(jnp.eye(3, dtype=u.dtype), jnp.ndim(dt))
    J_aa = eye3 + dt * jnp.stack([dr, dp, zero3], axis=1)
    if motion == "rigid":
        J_vv = eye3 - skew(w) * dt
        J_vw = skew(v) * dt
    else:
        J_vv = J_vw = None
    return J_pa, R, J_aa, _euler_trig(sr, cr, sp, cp), J_vv, J_vw


def transition_jacobian(x, dt, motion: str = "ros"):
    """Dense F = ∂f/∂x, for tests and reference implementations only.

    Args:
        x: the state (n,).
        dt: the step [s].
        motion: ``"ros"`` or ``"rigid"``.

    Returns:
        (n, n).
    """
    J_pa, R, J_aa, E, J_vv, J_vw = transition_blocks(x, dt, motion)
    F = jnp.eye(x.shape[0], dtype=x.dtype)
    F = F.at[POS, ATT].set(J_pa)
    F = F.at[POS, VEL].set(R * dt)
    F = F.at[POS, ACC].set(R * (0.5 * dt * dt))
    F = F.at[ATT, ATT].set(J_aa)
    F = F.at[ATT, RATE].set(E * dt)
    F = F.at[VEL, ACC].set(jnp.eye(3, dtype=x.dtype) * dt)
    if J_vv is not None:
        F = F.at[VEL, VEL].set(J_vv)
        F = F.at[VEL, RATE].set(J_vw)
    return F


_mm = mm_small


def _apply_F_top(M, blocks, dt):
    """Rows 0-8 (pose and velocity) of F @ M for an (n, k) M, using F's block
    structure; F's rows 9 on (rates, accelerations, biases) are the identity's."""
    J_pa, R, J_aa, E, J_vv, J_vw = blocks
    p, o, v, w, a = M[POS], M[ATT], M[VEL], M[RATE], M[ACC]
    new_p = p + _mm(J_pa, o) + _mm(R, v * dt + a * (0.5 * dt * dt))
    new_o = _mm(J_aa, o) + _mm(E * dt, w)
    new_v = (v if J_vv is None else _mm(J_vv, v) + _mm(J_vw, w)) + a * dt
    return jnp.concatenate([new_p, new_o, new_v], axis=0)


def _apply_Ft_sym(M, blocks, dt):
    """M Fᵀ for M = F P with P symmetric, which is symmetric: only the 15 upper
    3×3 blocks are computed (column blocks of Fᵀ applied to row blocks of M), the
    lower ones are their transposes and the diagonal blocks are symmetrised.  The
    result is exactly symmetric without a transpose of a P-sized array."""
    J_pa, R, J_aa, E, J_vv, J_vw = blocks
    nblk = M.shape[0] // 3

    def block(Mr, c):
        p, o, v, w, a = Mr[:, POS], Mr[:, ATT], Mr[:, VEL], Mr[:, RATE], Mr[:, ACC]
        if c == 0:
            return p + _mm(o, mT(J_pa)) + _mm(v * dt + a * (0.5 * dt * dt), mT(R))
        if c == 1:
            return _mm(o, mT(J_aa)) + _mm(w, mT(E * dt))
        if c == 2:
            return (v if J_vv is None else _mm(v, mT(J_vv)) + _mm(w, mT(J_vw))) + a * dt
        return Mr[:, 3 * c:3 * c + 3]

    up = {}
    for r in range(nblk):
        Mr = M[3 * r:3 * r + 3]
        for c in range(r, nblk):
            b = block(Mr, c)
            up[r, c] = 0.5 * (b + mT(b)) if r == c else b
    rows = [jnp.concatenate([up[r, c] if r <= c else mT(up[c, r]) for c in range(nblk)], axis=1)
            for r in range(nblk)]
    return jnp.concatenate(rows, axis=0)


@trailing_batch
def predict_cov(P, x, dt, Q, motion: str = "ros"):
    """P⁻ = F P Fᵀ + dt Q with F linearised at the prior mean, exactly symmetric.

    Args:
        P: (n, n, *b) covariance; n = 15, or 21 with bias states (identity rows of F).
        x: (n, *b) the prior mean.
        dt: the step [s].
        Q: (n, n) process-noise rate, shared by every episode of a batch.
        motion: ``"ros"`` or ``"rigid"``.

    Returns:
        P⁻, shaped as ``P``.
    """
    blocks = transition_blocks(x, dt, motion)
    # F P's changed rows 0-8 under a cond on "time elapsed" (dt = 0 makes F = I
    # exactly, so the false branch is the same value).  The conditional is a fusion
    # boundary: they are computed once into a buffer instead of inside every entry
    # of F P Fᵀ (see _update.kalman_update, "Speed").  Under vmap it is a select.
    top = jax.lax.cond(jnp.any(dt != 0), lambda P, b: _apply_F_top(P, b, dt), lambda P, b: P[:9], P, blocks)
    FP = jnp.concatenate([top, P[9:]], axis=0)
    FPFt = _apply_Ft_sym(FP, blocks, dt)
    return FPFt + dt * bcast(0.5 * (Q + Q.T), jnp.ndim(dt))
