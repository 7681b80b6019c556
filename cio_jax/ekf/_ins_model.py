"""The strapdown INS's model: SO(3) on leading axes, the nominal step, the exact
error-state transition F, the covariance prediction and the reset (docs/ekf.md,
"The strapdown INS"; the filter is ``_ins.make_ins``).

Nominal state (16 numbers, ``x``)::

    0-2  p    position, world (z up, g = (0, 0, -9.81))
    3-5  v    velocity, world
    6-9  q    unit quaternion (w, x, y, z), body -> world
    10-12 b_a accelerometer bias, body
    13-15 b_g gyro bias, body

Error state (15 numbers, the covariance ``P``): δp, δv, δθ, δb_a, δb_g, with the
attitude error *local* (body frame): q_true = q ⊗ Exp(δθ) (Solà, "Quaternion
kinematics for the error-state Kalman filter", arXiv 1711.02508, §5.3, §6.1 "local
angular error"); every other error is additive (x_true = x + δx).

The IMU is the input, never a measurement.  Sample k holds the interval means of
the specific force ã and the angular rate ω̃ over (t_{k-1}, t_k] (what the
integrating IMU of ``cio_jax.sensors`` reports); with ω = ω̃ − b_g, f = ã − b_a,
Δθ = ω dt and the mid-interval rotation R_m = R(q) Exp(Δθ/2)::

    a_w = R_m f + g
    p  += v dt + a_w dt²/2,   v += a_w dt,   q ← q ⊗ Exp(Δθ)        (biases constant)

The error-state transition F is the exact Jacobian of that step through the
error composition (tests check it against ``jax.jacfwd``), J_r the right Jacobian
of SO(3), u = Exp(Δθ/2) f, C = ½ R Exp(Δθ/2) [f]× J_r(Δθ/2)::

    F_pv = I dt, F_pθ = F_vθ dt/2, F_pa = F_va dt/2, F_pg = F_vg dt/2
    F_vθ = −R [u]× dt,  F_va = −R_m dt,  F_vg = C dt²
    F_θθ = Exp(Δθ)ᵀ,    F_θg = −J_r(Δθ) dt

Process noise only from the IMU: the sample's white noise (variance
density²/dt per axis, ``SensorParams``' model) enters through G = −F[:, b] (the
input enters exactly where the bias does), and the biases random-walk with
variance rw² dt per step.  Nothing else is added to the velocity or the attitude.
"""

from __future__ import annotations

import jax.numpy as jnp

from cio_jax.ekf._ins_types import EBA, EBG, EP, ETH, EV, I_ETH, N_ERROR, XBA, XBG, XP, XQ, XV
from cio_jax.ekf._model import GRAVITY, bcast, mm_small, mT, mv_small, skew, trailing_batch


# --------------------------------------------------------------------------- SO(3), leading axes

@trailing_batch
def qmul(p, q):
    """Hamilton product, quaternions laid out (4, *b)."""
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return jnp.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                      pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw])


@trailing_batch
def qconj(q):
    return jnp.concatenate([q[:1], -q[1:]])


def _angle(r):
    t2 = jnp.sum(r * r, axis=0)
    small = t2 < 1e-12
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    return t2, t, small


@trailing_batch
def qexp(r):
    """Exp: rotation vector (3, *b) -> unit quaternion (4, *b); exact at zero."""
    t2, t, small = _angle(r)
    s = jnp.where(small, 0.5 - t2 / 48.0, jnp.sin(0.5 * t) / t)
    c = jnp.where(small, 1.0 - t2 / 8.0, jnp.cos(0.5 * t))
    return jnp.concatenate([c[None], s * r])


@trailing_batch
def qlog(q):
    """Log: unit quaternion (4, *b) -> rotation vector (3, *b), angle in [0, π]."""
    q = q * jnp.where(q[0] < 0, -1.0, 1.0)
    v = q[1:]
    s2 = jnp.sum(v * v, axis=0)
    small = s2 < 1e-24
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    k = jnp.where(small, 2.0 / jnp.maximum(q[0], 1e-30), 2.0 * jnp.arctan2(s, q[0]) / s)
    return k * v


@trailing_batch
def qrot(q):
    """R(q) (3, 3, *b), body -> world."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])])


@trailing_batch
def right_jacobian(r):
    """J_r(r) of SO(3) (3, 3, *b): Exp(r + ε) ≈ Exp(r) Exp(J_r ε)."""
    t2, t, small = _angle(r)
    a = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / jnp.where(small, 1.0, t2))
    b = jnp.where(small, 1.0 / 6.0 - t2 / 120.0, (t - jnp.sin(t)) / jnp.where(small, 1.0, t2 * t))
    K = skew(r)
    eye = bcast(jnp.eye(3, dtype=r.dtype), r.ndim - 1)
    return eye - a * K + b * mm_small(K, K)


# --------------------------------------------------------------------------- nominal model

@trailing_batch
def propagate_nominal(x, gyro, accel, dt):
    """The nominal step (module doc), x (16, *b), IMU (3, *b), dt (*b)."""
    q, ba, bg = x[XQ], x[XBA], x[XBG]
    w = gyro - bg
    f = accel - ba
    dth = w * dt
    R = qrot(q)
    Rm = mm_small(R, qrot(qexp(0.5 * dth)))
    a_w = mv_small(Rm, f) + bcast(jnp.array([0.0, 0.0, -GRAVITY], x.dtype), x.ndim - 1)
    p = x[XP] + x[XV] * dt + a_w * (0.5 * dt * dt)
    v = x[XV] + a_w * dt
    qn = qmul(q, qexp(dth))
    qn = qn / jnp.sqrt(jnp.sum(qn * qn, axis=0))
    return jnp.concatenate([p, v, qn, ba, bg])


@trailing_batch
def inject(x, dx):
    """x ⊕ δx: additive errors, q ⊗ Exp(δθ) (normalised)."""
    q = qmul(x[XQ], qexp(dx[ETH]))
    q = q / jnp.sqrt(jnp.sum(q * q, axis=0))
    return jnp.concatenate([x[XP] + dx[EP], x[XV] + dx[EV], q, x[XBA] + dx[EBA], x[XBG] + dx[EBG]])


@trailing_batch
def difference(xa, xb):
    """xa ⊖ xb (the error δx with xa = xb ⊕ δx)."""
    dth = qlog(qmul(qconj(xb[XQ]), xa[XQ]))
    return jnp.concatenate([xa[XP] - xb[XP], xa[XV] - xb[XV], dth, xa[XBA] - xb[XBA], xa[XBG] - xb[XBG]])


@trailing_batch
def transition_blocks(x, gyro, accel, dt):
    """Non-identity blocks of F and the two noise-input matrices (divided by dt).

    Returns a dict with F blocks ``pv`` (scalar dt), ``pth``, ``pa``, ``pg``, ``vth``,
    ``va``, ``vg``, ``thth``, ``thg`` and noise blocks: ``Ga`` (the accelerometer
    noise → (δp, δv): (½dt R_m, R_m)) and ``Gg`` (gyro noise → (δp, δv, δθ)), both
    per unit input (x⁺ += G n dt for an input error n)."""
    q, ba, bg = x[XQ], x[XBA], x[XBG]
    w = gyro - bg
    f = accel - ba
    dth = w * dt
    R = qrot(q)
    Rh = qrot(qexp(0.5 * dth))
    Rm = mm_small(R, Rh)
    u = mv_small(Rh, f)
    vth = -mm_small(R, skew(u)) * dt
    va = -Rm * dt
    C = 0.5 * mm_small(Rm, mm_small(skew(f), right_jacobian(0.5 * dth)))
    vg = C * (dt * dt)
    Jr = right_jacobian(dth)
    thth = mT(qrot(qexp(dth)))
    thg = -Jr * dt
    half = 0.5 * dt
    return dict(pv=dt, pth=vth * half, pa=va * half, pg=vg * half, vth=vth, va=va, vg=vg, thth=thth, thg=thg,
                Ga=(Rm * half, Rm), Gg=(-C * (dt * half), -C * dt, Jr))


_NB = 5   # 3-blocks: p, v, θ, b_a, b_g


def _F_row_blocks(blk):
    """F as {row block: [(col block, M or None (identity) or scalar)]}."""
    return {0: [(0, None), (1, blk["pv"]), (2, blk["pth"]), (3, blk["pa"]), (4, blk["pg"])],
            1: [(1, None), (2, blk["vth"]), (3, blk["va"]), (4, blk["vg"])],
            2: [(2, blk["thth"]), (4, blk["thg"])],
            3: [(3, None)], 4: [(4, None)]}


def _apply(M, B):
    """M @ B for M None (identity), a scalar (*b) or a (3, 3, *b) matrix; B (3, k, *b)."""
    if M is None:
        return B
    if M.ndim == B.ndim:
        return mm_small(M, B)
    return M * B


def _apply_T(B, M):
    """B @ Mᵀ for B (k, 3, *b)."""
    if M is None:
        return B
    if M.ndim == B.ndim:
        return mm_small(B, mT(M))
    return B * M


def dense_F(blk, dtype, bshape=()):
    """Dense F (15, 15, *b) from ``transition_blocks`` (tests, references)."""
    F = jnp.zeros((N_ERROR, N_ERROR) + bshape, dtype)
    eye = bcast(jnp.eye(3, dtype=dtype), len(bshape))
    for r, cols in _F_row_blocks(blk).items():
        for c, M in cols:
            val = eye if M is None else (M if jnp.ndim(M) == 2 + len(bshape) else eye * M)
            F = F.at[3 * r:3 * r + 3, 3 * c:3 * c + 3].set(jnp.broadcast_to(val, (3, 3) + bshape))
    return F


@trailing_batch
def predict_cov(P, blk, var_a, var_g, var_ba, var_bg, dt):
    """P⁻ = F P Fᵀ + Q, exactly symmetric (upper blocks mirrored).  ``var_a``,
    ``var_g``: input variance rate (density² + held²·dt), so that the input noise
    n ~ N(0, var/dt) per axis adds G var dt Gᵀ; ``var_ba``, ``var_bg``: bias
    random-walk rates (rw²)."""
    Fr = _F_row_blocks(blk)
    Pb = [P[3 * c:3 * c + 3] for c in range(_NB)]                     # row blocks (3, 15, *b)
    FP = [sum(_apply(M, Pb[c]) for c, M in Fr[r]) for r in range(_NB)]  # (3, 15, *b)
    up = {}
    for r in range(_NB):
        for s in range(r, _NB):
            b = sum(_apply_T(FP[r][:, 3 * c:3 * c + 3], M) for c, M in Fr[s])
            up[r, s] = 0.5 * (b + mT(b)) if r == s else b
    # Q: the IMU noise through G, the bias random walks
    Ga, Gg = blk["Ga"], blk["Gg"]
    qa, qg = var_a * dt, var_g * dt
    for r in range(3):
        for s in range(r, 3):
            term = qg * mm_small(Gg[r], mT(Gg[s]))
            if r < 2 and s < 2:
                term = term + qa * mm_small(Ga[r], mT(Ga[s]))
            if r == s:
                term = 0.5 * (term + mT(term))
            up[r, s] = up[r, s] + term
    eye = bcast(jnp.eye(3, dtype=P.dtype), P.ndim - 2)
    up[3, 3] = up[3, 3] + eye * (var_ba * dt)
    up[4, 4] = up[4, 4] + eye * (var_bg * dt)
    rows = [jnp.concatenate([up[r, s] if r <= s else mT(up[s, r]) for s in range(_NB)], axis=1)
            for r in range(_NB)]
    return jnp.concatenate(rows, axis=0)


@trailing_batch
def reset(x, P, dx):
    """Inject δx̂ into x and reset P ← G P Gᵀ, G = blockdiag(I, I, J_r(δθ̂), I, I)."""
    x = inject(x, dx)
    J = right_jacobian(dx[ETH])
    top, mid, bot = P[:I_ETH], P[ETH], P[I_ETH + 3:]
    P = jnp.concatenate([top, mm_small(J, mid), bot], axis=0)
    left, midc, right = P[:, :I_ETH], P[:, ETH], P[:, I_ETH + 3:]
    P = jnp.concatenate([left, mm_small(midc, mT(J)), right], axis=1)
    return x, P


def reset_jacobian(dth):
    """The reset's attitude block, J_r(δθ̂) (tests)."""
    return right_jacobian(dth)


# --------------------------------------------------------------------------- measurements

@trailing_batch
def body_velocity(x):
    """v_b = Rᵀ v and its error Jacobians (H_v = Rᵀ, H_θ = [v_b]×)."""
    R = qrot(x[XQ])
    vb = mv_small(mT(R), x[XV])
    return vb, mT(R), skew(vb)


def forward_axis_body(R):
    """e ∝ e_y × (Rᵀ e_z) = (R22, 0, −R20): along level ground, ⟂ the axle."""
    ex, ez = R[2, 2], -R[2, 0]
    nrm = jnp.sqrt(ex * ex + ez * ez)
    return jnp.stack([ex / nrm, jnp.zeros_like(ex), ez / nrm])
