"""A strapdown inertial navigation system (INS) with an error-state EKF, as
``make_ins(config) -> (init, step)`` (docs/ekf.md, "The strapdown INS").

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

A gyro or accelerometer 3-vector with a non-finite component or a component at
the sensor's range (``InsParams.gyro_limit``, ``accel_limit``) is *held*: the
step propagates with the last good sample of that sensor (zero-order hold) and
adds ``held_gyro_std``² / ``held_accel_std``² to the input variance of that step
(``InsOutputs.held`` flags it).

Measurements (each a masked, gated Joseph-form update, ``_update.kalman_update``,
followed by the injection x ← x ⊕ δx̂ and the reset P ← G P Gᵀ, G = blockdiag(I,
I, J_r(δθ̂), I, I), Solà §6.3):

* ``zupt``: 0 = v + ε while ``inputs.zupt`` (the pre-mission rest of ``_align``);
* ``aid``: an attitude reference quaternion q_a (an AHRS): the world-frame
  rotation error Log(q_a ⊗ q⁻¹) ≈ R δθ, its x, y components (tilt) and with
  ``aid="tilt+heading"`` its z component (heading); NaN = no update;
* collision: μ_n = N̂ᵀ Rᵀ v + ε (N̂ in the body frame, the 1-D normal update of the
  paper's §3.1 in the form of docs/ekf.md; μ_n the mean rebound of a flying impact,
  0 while ``inputs.rolling``): H_v = N̂ᵀRᵀ, H_θ = N̂ᵀ[v_b]×;
* wheel: the forward speed eᵀ Rᵀ v (e the body-frame unit vector along level
  ground perpendicular to the axle, body y; treated as known at the estimate);
* ground, while ``inputs.rolling``: 0 = (e_yᵀ Rᵀ v, e_zᵀ v) + ε (no velocity along
  the axle, none off level ground).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.ekf._filter import GROUND_STD, NORMAL_STD  # the measured σ_n, σ_ground (docs/ekf.md)
from cio_jax.ekf._model import GRAVITY, bcast, mm_small, mT, mv_small, skew, trailing_batch
from cio_jax.ekf._update import UpdateInfo, kalman_update

N_NOMINAL = 16
N_ERROR = 15
XP, XV, XQ, XBA, XBG = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 16)
EP, EV, ETH, EBA, EBG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
I_EP, I_EV, I_ETH, I_EBA, I_EBG = 0, 3, 6, 9, 12
ERROR_NAMES = ("dpx", "dpy", "dpz", "dvx", "dvy", "dvz", "dthx", "dthy", "dthz",
               "dbax", "dbay", "dbaz", "dbgx", "dbgy", "dbgz")
CONTACT_MODES_INS = ("none", "normal")
AID_MODES = ("none", "tilt", "tilt+heading")


class InsConfig(NamedTuple):
    """Static INS configuration (Python values; changing one recompiles).

    contact: ``"normal"`` (the 1-D collision update) or ``"none"`` (IMU only).
    wheel: fuse ``inputs.wheel`` (rolling forward speed).
    ground: while ``inputs.rolling``, the rolling-contact constraint.
    aid: ``"none"``, ``"tilt"`` or ``"tilt+heading"``: fuse ``inputs.attitude``
      (AHRS quaternion; NaN where none — decimate it to the aid rate, see
      ``decimate_aid``).
    zupt: zero-velocity updates where ``inputs.zupt`` (the pre-mission rest).
    store_cov: return the full 15×15 P for every step (the body-velocity
      covariance is always returned).
    """

    contact: str = "normal"
    wheel: bool = False
    ground: bool = False
    aid: str = "none"
    zupt: bool = True
    store_cov: bool = False


class InsParams(NamedTuple):
    """Traced INS parameters (SI units; gates in sigmas, ``inf`` = no gate)."""

    accel_density: jnp.ndarray   # () m/s²/√Hz: white noise of the accelerometer
    gyro_density: jnp.ndarray    # () rad/s/√Hz
    accel_bias_rw: jnp.ndarray   # () m/s³/√Hz: bias random walk
    gyro_bias_rw: jnp.ndarray    # () rad/s²/√Hz
    accel_limit: jnp.ndarray     # () m/s²: |component| ≥ limit: the sample is held
    gyro_limit: jnp.ndarray      # () rad/s
    held_accel_std: jnp.ndarray  # () m/s²: extra input σ of a held accelerometer sample
    held_gyro_std: jnp.ndarray   # () rad/s
    var_normal: jnp.ndarray      # () (m/s)²: σ_n² of the collision update
    normal_mean: jnp.ndarray     # () m/s: μ_n, the mean rebound of a flying impact (0 while ``inputs.rolling``)
    gate_contact: jnp.ndarray    # ()
    var_wheel: jnp.ndarray       # () (m/s)²
    gate_wheel: jnp.ndarray      # ()
    R_ground: jnp.ndarray        # (2, 2) (m/s)²: (lateral, off-ground)
    gate_ground: jnp.ndarray     # ()
    aid_tilt_std: jnp.ndarray    # () rad: σ of the AHRS tilt aid (per axis)
    aid_yaw_std: jnp.ndarray     # () rad: σ of the AHRS heading aid
    gate_aid: jnp.ndarray        # ()
    zupt_std: jnp.ndarray        # () m/s: σ of the zero-velocity update (per axis)
    gate_zupt: jnp.ndarray       # ()


class InsState(NamedTuple):
    x: jnp.ndarray       # (16,) nominal state
    P: jnp.ndarray       # (15, 15) error-state covariance
    hold: jnp.ndarray    # (6,) last good (gyro, accel) sample, raw


class InsInputs(NamedTuple):
    """One sample (a leading time axis for ``run_ins``)."""

    dt: jnp.ndarray          # () s since the previous sample (0 for the first: no propagation)
    gyro: jnp.ndarray        # (3,) rad/s, interval mean, body
    accel: jnp.ndarray       # (3,) m/s², interval-mean specific force, body (+9.81 z at rest)
    attitude: jnp.ndarray    # (4,) aid quaternion (w, x, y, z) body -> world; NaN = none
    collision: jnp.ndarray   # () bool
    normal: jnp.ndarray      # (3,) collision normal, body frame (from the wall into the robot)
    wheel: jnp.ndarray       # () m/s forward speed, NaN = none
    rolling: jnp.ndarray     # () bool
    zupt: jnp.ndarray        # () bool: zero-velocity update now (pre-mission rest)


class InsOutputs(NamedTuple):
    x: jnp.ndarray            # (16,) posterior nominal state
    P: jnp.ndarray | None     # (15, 15) (config.store_cov)
    v_body: jnp.ndarray       # (3,) Rᵀ v
    P_v_body: jnp.ndarray     # (3, 3) its covariance, to first order (velocity and attitude errors)
    P_v: jnp.ndarray          # (3, 3) covariance of the world-frame velocity
    tilt_std: jnp.ndarray     # (2,) σ of the world-frame tilt error (x, y)
    held: jnp.ndarray         # (2,) bool: gyro, accel sample held (masked)
    contact: UpdateInfo
    wheel: UpdateInfo | None
    ground: UpdateInfo | None
    aid: UpdateInfo | None
    zupt: UpdateInfo | None
    ok: jnp.ndarray           # bool: P finite with a positive diagonal, q finite, no bad S


#: AHRS aid σ (tilt, heading) [rad] and rate [Hz] of the evaluation (measured: docs/ekf.md)
AID_TILT_STD = 0.03
AID_YAW_STD = 0.05
AID_RATE_HZ = 1.0
#: σ of the pre-mission zero-velocity update [m/s]
ZUPT_STD = 0.02
#: μ_n of the collision update in flight [m/s]: the mean normal velocity N̂ᵀv_b at the
#: flagged samples of a flying impact (the rebound), measured from the truth with the
#: project's detector on table2 (+0.071 and +0.068 m/s on seeds 3 and 5, 16 episodes
#: each; docs/ekf.md).  Rolling impacts do not rebound (+0.006 on table3): 0 there.
INS_NORMAL_MEAN = 0.07


def default_ins_params(dtype=jnp.float64, sensor_params=None, *, normal_std=NORMAL_STD, normal_mean=INS_NORMAL_MEAN,
                       contact_gate=np.inf, wheel_std=0.05, wheel_gate=5.0, ground_std=GROUND_STD,
                       ground_gate=np.inf, aid_tilt_std=AID_TILT_STD, aid_yaw_std=AID_YAW_STD, aid_gate=np.inf,
                       zupt_std=ZUPT_STD, zupt_gate=np.inf, accel_limit=np.inf, gyro_limit=np.inf,
                       held_accel_std=5.0, held_gyro_std=0.5) -> InsParams:
    """INS parameters: IMU noise densities and bias random walks from
    ``sensor_params`` (a ``cio_jax.sensors.SensorParams``; default: the simulator's
    default IMU), the measured collision and ground σ of the EKF family."""
    from cio_jax.sensors.models import SensorParams

    sp = sensor_params if sensor_params is not None else SensorParams.default()
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return InsParams(
        accel_density=f(sp.accel_density), gyro_density=f(sp.gyro_density),
        accel_bias_rw=f(sp.accel_bias_rw), gyro_bias_rw=f(sp.gyro_bias_rw),
        accel_limit=f(accel_limit), gyro_limit=f(gyro_limit),
        held_accel_std=f(held_accel_std), held_gyro_std=f(held_gyro_std),
        var_normal=f(normal_std**2), normal_mean=f(normal_mean), gate_contact=f(contact_gate),
        var_wheel=f(wheel_std**2), gate_wheel=f(wheel_gate),
        R_ground=jnp.diag(f(np.broadcast_to(np.asarray(ground_std, float), (2,)) ** 2)), gate_ground=f(ground_gate),
        aid_tilt_std=f(aid_tilt_std), aid_yaw_std=f(aid_yaw_std), gate_aid=f(aid_gate),
        zupt_std=f(zupt_std), gate_zupt=f(zupt_gate))


def _check_config(config):
    if not isinstance(config, InsConfig):
        raise ConfigError(f"config: expected an InsConfig, got {type(config).__name__}")
    if config.contact not in CONTACT_MODES_INS:
        raise ConfigError(f"InsConfig.contact: expected one of {CONTACT_MODES_INS}, got {config.contact!r}")
    if config.aid not in AID_MODES:
        raise ConfigError(f"InsConfig.aid: expected one of {AID_MODES}, got {config.aid!r}")
    for name in ("wheel", "ground", "zupt", "store_cov"):
        if not isinstance(getattr(config, name), bool):
            raise ConfigError(f"InsConfig.{name}: expected a bool, got {getattr(config, name)!r}")


def ins_imu_only(config: InsConfig) -> InsConfig:
    """The IMU-only INS: no collision, wheel or ground updates (the alignment's
    zero-velocity updates and the attitude aid stay: they are not contact)."""
    return config._replace(contact="none", wheel=False, ground=False)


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


def _forward_axis_body(R):
    """e ∝ e_y × (Rᵀ e_z) = (R22, 0, −R20): along level ground, ⟂ the axle."""
    ex, ez = R[2, 2], -R[2, 0]
    nrm = jnp.sqrt(ex * ex + ez * ez)
    return jnp.stack([ex / nrm, jnp.zeros_like(ex), ez / nrm])


def _empty(dtype, bshape):
    z = jnp.zeros(bshape, dtype)
    f = jnp.zeros(bshape, bool)
    return UpdateInfo(nis=z, dof=z, accepted=f, bad=f, logdet=z)


def make_ins(config: InsConfig = InsConfig()):
    """Build ``(init, step)`` for a static ``config``.

    ``init(x0, P0) -> InsState`` (x0 (16,), P0 (15, 15); the hold buffer starts at
    the at-rest IMU reading of x0: gyro b_g, specific force Rᵀ(0, 0, g) + b_a);
    ``step(state, inputs, params) -> (state, InsOutputs)``: pure, jit/vmap/scan-able,
    and runs on the episode-minor layout of ``run_ins_batch`` (trailing batch axes).
    """
    _check_config(config)

    @trailing_batch
    def init(x0, P0) -> InsState:
        x0 = jnp.asarray(x0)
        P0 = jnp.asarray(P0, x0.dtype)
        if x0.shape[:1] != (N_NOMINAL,) or P0.shape[:2] != (N_ERROR, N_ERROR):
            raise ConfigError(f"init: expected x0 ({N_NOMINAL},) [p, v, q, b_a, b_g] and P0 ({N_ERROR}, {N_ERROR}), "
                              f"got {x0.shape} and {P0.shape}")
        R = qrot(x0[XQ])
        f0 = R[2] * GRAVITY + x0[XBA]       # Rᵀ e_z g
        return InsState(x0, P0, jnp.concatenate([x0[XBG], f0]))

    @trailing_batch
    def step(state: InsState, inp: InsInputs, params: InsParams):
        x, P, hold = state
        dtype = P.dtype
        nb = P.ndim - 2
        bshape = P.shape[2:]
        dt = jnp.asarray(inp.dt, dtype)

        # IMU: hold a masked (non-finite or saturated) 3-vector at its last good value
        gyro = jnp.asarray(inp.gyro, dtype)
        accel = jnp.asarray(inp.accel, dtype)
        g_ok = jnp.all(jnp.isfinite(gyro) & (jnp.abs(gyro) < params.gyro_limit), axis=0)
        a_ok = jnp.all(jnp.isfinite(accel) & (jnp.abs(accel) < params.accel_limit), axis=0)
        gyro = jnp.where(g_ok, gyro, hold[:3])
        accel = jnp.where(a_ok, accel, hold[3:])
        hold = jnp.concatenate([gyro, accel])

        # 1. propagate (dt = 0 at the first sample: F = I, Q = 0)
        blk = transition_blocks(x, gyro, accel, dt)
        var_a = params.accel_density**2 + jnp.where(a_ok, 0.0, params.held_accel_std**2 * dt)
        var_g = params.gyro_density**2 + jnp.where(g_ok, 0.0, params.held_gyro_std**2 * dt)
        # under a cond on "any episode's time advanced" (dt = 0: F = I, Q = 0): a fusion
        # boundary, so that P⁻ is computed once into a buffer instead of re-derived inside
        # each update that reads it (measured: the step with any update 15× slower
        # without it; docs/ekf.md, "Speed"); a select under vmap
        P = jax.lax.cond(jnp.any(dt > 0),
                         lambda P, blk, va, vg, vba, vbg, dt: predict_cov(P, blk, va, vg, vba, vbg, dt),
                         lambda P, *_: P, P, blk, var_a, var_g, params.accel_bias_rw**2, params.gyro_bias_rw**2, dt)
        x = propagate_nominal(x, gyro, accel, dt)
        zero_dx = jnp.zeros((N_ERROR,) + bshape, dtype)
        bad = jnp.zeros(bshape, bool)

        def update(x, P, y, H, R, mask, gate):
            starts = tuple(st for st, _ in H)

            def run(x, P, y, Ms, mask):
                dx, P, info = kalman_update(zero_dx, P, y, tuple(zip(starts, Ms)), R, mask, gate)
                # the injection and reset under a cond on "any episode accepted" (δx̂ = 0
                # otherwise, where the reset is the identity): a fusion boundary, and
                # skipped where nothing was accepted
                x, P = jax.lax.cond(jnp.any(info.accepted), reset, lambda x, P, dx: (x, P), x, P, dx)
                return x, P, info

            # the whole update under a cond on "any episode has this measurement" (no
            # episode: x, P unchanged and the empty UpdateInfo, exactly what the masked
            # update gives): most steps of the aid and the zero-velocity update skip it.
            # Under vmap both become selects with the same values (docs/ekf.md, "Speed").
            return jax.lax.cond(jnp.any(mask), run, lambda x, P, y, Ms, mask: (x, P, _empty(dtype, bshape)),
                                x, P, y, tuple(M for _, M in H), mask)

        # 2. zero-velocity update (pre-mission rest only)
        info_z = None
        if config.zupt:
            zm = jnp.broadcast_to(jnp.asarray(inp.zupt, bool), (3,) + bshape)
            x, P, info_z = update(x, P, -x[XV], ((I_EV, None),), jnp.eye(3, dtype=dtype) * params.zupt_std**2,
                                  zm, params.gate_zupt)
            bad = bad | info_z.bad

        # 3. attitude aid
        info_aid = None
        if config.aid != "none":
            qa = jnp.asarray(inp.attitude, dtype)
            aok = jnp.all(jnp.isfinite(qa), axis=0)
            qa = jnp.where(aok, qa, x[XQ])
            r_w = qlog(qmul(qa, qconj(x[XQ])))          # ≈ R δθ (world-frame error)
            R = qrot(x[XQ])
            if config.aid == "tilt":
                y, Hm = r_w[:2], R[:2]
                Ra = jnp.eye(2, dtype=dtype) * params.aid_tilt_std**2
            else:
                y, Hm = r_w, R
                Ra = jnp.diag(jnp.stack([params.aid_tilt_std**2, params.aid_tilt_std**2, params.aid_yaw_std**2]))
            x, P, info_aid = update(x, P, y, ((I_ETH, Hm),), Ra, jnp.broadcast_to(aok, y.shape), params.gate_aid)
            bad = bad | info_aid.bad

        # 4. collision: 0 = N̂ᵀ Rᵀ v + ε
        if config.contact == "none":
            info_c = _empty(dtype, bshape)
        else:
            N = jnp.asarray(inp.normal, dtype)
            nn = jnp.sum(N * N, axis=0)
            valid = jnp.asarray(inp.collision, bool) & jnp.all(jnp.isfinite(N), axis=0) & (nn > 1e-6)
            N = jnp.where(valid, N, bcast(jnp.array([1.0, 0.0, 0.0], dtype), nb))
            n_hat = N / jnp.sqrt(jnp.where(valid, nn, 1.0))
            vb, Hv, Hth = body_velocity(x)
            hv = mv_small(mT(Hv), n_hat)                 # (N̂ᵀ Rᵀ)ᵀ = R N̂
            hth = mv_small(mT(Hth), n_hat)
            mu = jnp.where(jnp.asarray(inp.rolling, bool), 0.0, params.normal_mean)   # the rebound: flying only
            y = (mu - jnp.sum(n_hat * vb, axis=0))[None]
            x, P, info_c = update(x, P, y, ((I_EV, hv[None]), (I_ETH, hth[None])),
                                  jnp.reshape(params.var_normal, (1, 1)), valid[None], params.gate_contact)
            bad = bad | info_c.bad

        # 5. wheel odometry: forward speed eᵀ Rᵀ v
        info_w = None
        if config.wheel:
            R = qrot(x[XQ])
            e = _forward_axis_body(R)
            vb, Hv, Hth = body_velocity(x)
            z = jnp.asarray(inp.wheel, dtype)
            hv = mv_small(mT(Hv), e)
            hth = mv_small(mT(Hth), e)
            x, P, info_w = update(x, P, (z - jnp.sum(e * vb, axis=0))[None], ((I_EV, hv[None]), (I_ETH, hth[None])),
                                  jnp.reshape(params.var_wheel, (1, 1)), jnp.isfinite(z)[None], params.gate_wheel)
            bad = bad | info_w.bad

        # 6. ground: (e_yᵀ Rᵀ v, e_zᵀ v) = 0 while rolling
        info_gr = None
        if config.ground:
            vb, Hv, Hth = body_velocity(x)
            zero = jnp.zeros_like(vb[0])
            Mv = jnp.stack([Hv[1], jnp.stack([zero, zero, zero + 1.0])])      # (2, 3, *b)
            Mth = jnp.stack([Hth[1], jnp.stack([zero, zero, zero])])
            y = -jnp.stack([vb[1], x[XV][2]])
            roll_ok = jnp.broadcast_to(jnp.asarray(inp.rolling, bool), (2,) + bshape)
            x, P, info_gr = update(x, P, y, ((I_EV, Mv), (I_ETH, Mth)), params.R_ground, roll_ok, params.gate_ground)
            bad = bad | info_gr.bad

        vb, Hv, Hth = body_velocity(x)
        # cov(v_b) = [Rᵀ, [v_b]×] P[(v, θ)] [Rᵀ, [v_b]×]ᵀ
        J = jnp.concatenate([Hv, Hth], axis=1)                                # (3, 6, *b)
        Pvt = P[3:9, 3:9]
        Pvb = mm_small(mm_small(J[:, :3], Pvt[:3]) + mm_small(J[:, 3:], Pvt[3:]), mT(J))
        Pvb = 0.5 * (Pvb + mT(Pvb))
        R = qrot(x[XQ])
        Pth_w = mm_small(mm_small(R, P[ETH, ETH]), mT(R))
        tilt_std = jnp.sqrt(jnp.maximum(jnp.stack([Pth_w[0, 0], Pth_w[1, 1]]), 0.0))
        d = jnp.diagonal(P, axis1=0, axis2=1)
        ok = (jnp.all(jnp.isfinite(P), axis=(0, 1)) & jnp.all(d > 0, axis=-1) & jnp.all(jnp.isfinite(x), axis=0)
              & ~bad)
        out = InsOutputs(x=x, P=P if config.store_cov else None, v_body=vb, P_v_body=Pvb, P_v=P[EV, EV], tilt_std=tilt_std,
                         held=jnp.stack([~g_ok, ~a_ok]), contact=info_c, wheel=info_w, ground=info_gr, aid=info_aid,
                         zupt=info_z, ok=ok)
        return InsState(x, P, hold), out

    return init, step


# --------------------------------------------------------------------------- runs

def run_ins(config: InsConfig, params: InsParams, inputs: InsInputs, x0, P0):
    """Scan the INS over one episode (``inputs`` with a leading time axis).
    Returns ``(final InsState, InsOutputs stacked over time)``; batch with
    ``jax.vmap(run_ins, in_axes=(None, None, 0, 0, 0))`` (config static: wrap in
    ``functools.partial`` before ``jax.jit``)."""
    init, step = make_ins(config)
    return jax.lax.scan(lambda s, u: step(s, u, params), init(x0, P0), inputs)


def run_ins_batch(config: InsConfig, params: InsParams, inputs: InsInputs, x0, P0):
    """E episodes at once on the episode-minor layout (as ``run_batch``): ``inputs``
    (E, T, ...), x0 (E, 16), P0 (E, 15, 15) → ``InsOutputs`` (E, T, ...).  The same
    numbers as ``vmap(run_ins)`` (tested).  Not jitted; params shared."""
    init, step = make_ins(config)
    x0 = jnp.asarray(x0)
    P0 = jnp.asarray(P0, x0.dtype)
    E = x0.shape[0]
    if x0.shape != (E, N_NOMINAL) or P0.shape != (E, N_ERROR, N_ERROR):
        raise ConfigError(f"run_ins_batch: expected x0 (E, {N_NOMINAL}) and P0 (E, {N_ERROR}, {N_ERROR}), "
                          f"got {x0.shape} and {P0.shape}")
    for name, arr in zip(InsInputs._fields, inputs):
        if jnp.shape(arr)[:1] != (E,) or jnp.ndim(arr) < 2:
            raise ConfigError(f"run_ins_batch: inputs.{name}: expected a leading (E={E}, T) axis pair, "
                              f"got shape {jnp.shape(arr)}")
    to_minor = lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1)  # noqa: E731
    state = init(to_minor(x0), to_minor(P0))
    seq = InsInputs(*(to_minor(a) for a in inputs))
    _, out = jax.lax.scan(lambda s, u: step(s, u, params), state, seq)
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0), out)


def make_ins_inputs(time, gyro, accel, attitude=None, collision=None, normal=None, wheel=None, rolling=None,
                    zupt=None, dtype=None) -> InsInputs:
    """``InsInputs`` from per-sample arrays with leading axes (..., T) (dt = 0 at
    the first sample); missing fields: no update (NaN attitude/wheel, False
    flags).  numpy in, jax out."""
    if dtype is None:
        dtype = jnp.zeros(()).dtype
    time = np.asarray(time, np.float64)
    dt = np.diff(time, axis=-1, prepend=time[..., :1])
    if np.any(dt < 0):
        raise ConfigError("time: expected non-decreasing sample times")
    shape = time.shape
    fill = lambda a, tail, v, dt_=None: np.full(shape + tail, v, dt_) if a is None else a  # noqa: E731
    attitude = fill(attitude, (4,), np.nan)
    collision = fill(collision, (), False, bool)
    normal = fill(normal, (3,), 0.0)
    wheel = fill(wheel, (), np.nan)
    rolling = fill(rolling, (), False, bool)
    zupt = fill(zupt, (), False, bool)
    for name, arr, tail in (("gyro", gyro, (3,)), ("accel", accel, (3,)), ("attitude", attitude, (4,)),
                            ("collision", collision, ()), ("normal", normal, (3,)), ("wheel", wheel, ()),
                            ("rolling", rolling, ()), ("zupt", zupt, ())):
        if np.shape(arr) != shape + tail:
            raise ConfigError(f"{name}: expected shape {shape + tail}, got {np.shape(arr)}")
    f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    b = lambda a: jnp.asarray(a, bool)  # noqa: E731
    return InsInputs(dt=f(dt), gyro=f(gyro), accel=f(accel), attitude=f(attitude), collision=b(collision),
                     normal=f(normal), wheel=f(wheel), rolling=b(rolling), zupt=b(zupt))


def decimate_aid(attitude, time, rate_hz):
    """Keep the aid quaternion at ``rate_hz`` (one sample per 1/rate_hz s, from the
    first), NaN elsewhere; ``rate_hz`` = inf or ≤ 0 handled as every sample / none."""
    att = np.array(attitude, float, copy=True)
    if rate_hz is None or rate_hz <= 0:
        att[...] = np.nan
        return att
    if not np.isfinite(rate_hz):
        return att
    t = np.asarray(time, float)
    t = t - t[..., :1]
    k = np.floor(t * rate_hz + 1e-9)
    keep = np.diff(k, axis=-1, prepend=-1.0) > 0
    att[~keep] = np.nan
    return att
