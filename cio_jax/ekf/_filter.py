"""The CIO EKF: robot_localization's 15-state EKF, IMU updates and the collision
pseudo-measurements of the paper (14, 15), as ``make_ekf(config) -> (init, step)``.

One step per IMU sample k (time t_k, dt_k = t_k − t_{k−1}, dt_0 = 0):

1. predict by dt_k (``_model``): x⁻ = f(x), P⁻ = F P Fᵀ + dt Q;
2. optional AHRS attitude (roll, pitch, yaw from the quaternion), angle-wrapped;
3. gyro → (vroll, vpitch, vyaw);
4. accelerometer → (ax, ay, az) after removing gravity, a = f + Rᵀg, with the AHRS
   attitude when fused (as robot_localization does when the IMU message carries an
   orientation) and otherwise the current attitude estimate.  With
   ``gravity_coupling=True`` the raw specific force is fused instead through
   h(x) = a − Rᵀ(rpy) g and its attitude Jacobian (a consistent EKF; not
   robot_localization's behaviour, which ignores that coupling);
5. collision pseudo-measurement when ``inputs.collision``: ``"parallel"`` — the
   paper's 3-D update z = v_∥ = v⁻ − (v⁻·N)/(N·N) N with covariance Σ_ε, H = [0 I 0]
   on the velocity; ``"normal"`` — the 1-D update 0 = N̂ᵀv with variance σ_n².

Every update is masked and gated (``_update.kalman_update``): NaN/Inf components
are skipped (robot_localization), a saturated sensor (|component| ≥ limit) skips
its whole 3-vector, a step without a collision is a zero-information update.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.ekf._model import (
    ACC, ATT, GRAVITY, I_ACC, I_ATT, I_RATE, I_VEL, N_STATE, RATE, ROS_DEFAULT_Q_DIAG, VEL,
    bcast, gravity_body_t, trailing_batch, predict_cov, rpy_from_quat, transition, wrap_angle,
)
from cio_jax.ekf._update import UpdateInfo, kalman_update

CONTACT_MODES = ("none", "parallel", "normal")


class EkfConfig(NamedTuple):
    """Static filter configuration (Python values; changing one recompiles).

    contact: ``"none"`` (the IMU-only baseline), ``"parallel"`` (the paper's 3-D
      parallel-velocity update, eq. 14–15) or ``"normal"`` (1-D Nᵀv = 0).
    use_attitude: fuse ``inputs.attitude`` (AHRS quaternion) when finite.
    gravity_coupling: fuse the raw specific force through h(x) = a − Rᵀg (see
      module doc); False is robot_localization's preprocessing.
    store_cov: return P for every step (needed for NEES; off for speed).
    """

    contact: str = "parallel"
    use_attitude: bool = False
    gravity_coupling: bool = False
    store_cov: bool = True


class EkfParams(NamedTuple):
    """Traced filter parameters (arrays: sweeping or differentiating them never
    recompiles).  Covariances in SI units; gates in sigmas (robot_localization's
    ``*_rejection_threshold``; ``inf`` = no gate, its default)."""

    Q: jnp.ndarray             # (15, 15) process-noise rate; P⁻ += dt Q
    R_gyro: jnp.ndarray        # (3, 3) (rad/s)²
    R_accel: jnp.ndarray       # (3, 3) (m/s²)²
    R_attitude: jnp.ndarray    # (3, 3) rad² (roll, pitch, yaw)
    R_contact: jnp.ndarray     # (3, 3) Σ_ε of the parallel update, (m/s)²
    var_normal: jnp.ndarray    # () σ_n² of the 1-D normal update, (m/s)²
    gate_gyro: jnp.ndarray     # () sigmas
    gate_accel: jnp.ndarray
    gate_attitude: jnp.ndarray
    gate_contact: jnp.ndarray
    gyro_limit: jnp.ndarray    # () rad/s: |ω_i| ≥ limit marks the sample saturated
    accel_limit: jnp.ndarray   # () m/s²


class EkfState(NamedTuple):
    x: jnp.ndarray  # (15,)
    P: jnp.ndarray  # (15, 15)


class EkfInputs(NamedTuple):
    """One sample (a leading time axis for ``run_filter``)."""

    dt: jnp.ndarray          # () s since the previous sample (0 for the first)
    gyro: jnp.ndarray        # (3,) rad/s, body
    accel: jnp.ndarray       # (3,) m/s², specific force, body (+9.81 z at hover)
    attitude: jnp.ndarray    # (4,) AHRS quaternion (w, x, y, z) world-from-body, NaN if none
    collision: jnp.ndarray   # () bool: apply the collision pseudo-measurement now
    normal: jnp.ndarray      # (3,) collision normal, body frame (from wall into robot)


class EkfOutputs(NamedTuple):
    x: jnp.ndarray            # (15,) posterior mean
    P: jnp.ndarray | None     # (15, 15) posterior covariance (config.store_cov)
    gyro: UpdateInfo
    accel: UpdateInfo
    attitude: UpdateInfo
    contact: UpdateInfo
    ok: jnp.ndarray           # bool: P finite with a positive diagonal, no non-PD S


def ros_default_Q(dtype=jnp.float64):
    """robot_localization's default process-noise rate, diag(0.05, …, 0.015)."""
    return jnp.diag(jnp.asarray(ROS_DEFAULT_Q_DIAG, dtype=dtype))


def default_params(dtype=jnp.float64, *, Q=None, gyro_std=0.01, accel_std=0.1, attitude_std=0.01,
                   contact_std=0.1, normal_std=0.05, gate=np.inf, contact_gate=np.inf,
                   gyro_limit=np.inf, accel_limit=np.inf) -> EkfParams:
    """Parameters with robot_localization's default Q and isotropic sensor noise."""
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    eye = jnp.eye(3, dtype=dtype)
    return EkfParams(
        Q=ros_default_Q(dtype) if Q is None else f(Q),
        R_gyro=eye * gyro_std**2, R_accel=eye * accel_std**2,
        R_attitude=eye * attitude_std**2, R_contact=eye * contact_std**2,
        var_normal=f(normal_std**2),
        gate_gyro=f(gate), gate_accel=f(gate), gate_attitude=f(gate), gate_contact=f(contact_gate),
        gyro_limit=f(gyro_limit), accel_limit=f(accel_limit),
    )


def _check_config(config: EkfConfig) -> None:
    if not isinstance(config, EkfConfig):
        raise ConfigError(f"config: expected an EkfConfig, got {type(config).__name__}")
    if config.contact not in CONTACT_MODES:
        raise ConfigError(f"EkfConfig.contact: expected one of {CONTACT_MODES}, got {config.contact!r}")
    for name in ("use_attitude", "gravity_coupling", "store_cov"):
        if not isinstance(getattr(config, name), bool):
            raise ConfigError(f"EkfConfig.{name}: expected a bool, got {getattr(config, name)!r}")


def imu_only(config: EkfConfig) -> EkfConfig:
    """The IMU-only baseline: the same filter without contact updates."""
    return config._replace(contact="none")


def _empty_info(dtype, bshape=()):
    z = jnp.zeros(bshape, dtype)
    f = jnp.zeros(bshape, bool)
    return UpdateInfo(nis=z, dof=z, accepted=f, bad=f, logdet=z)


@trailing_batch
def _gravity_body_jacobian(rpy):
    """∂(Rᵀg)/∂rpy for Rᵀg = g (sin p, −cos p sin r, −cos p cos r); rpy (3, *b)."""
    sr, cr, sp, cp = jnp.sin(rpy[0]), jnp.cos(rpy[0]), jnp.sin(rpy[1]), jnp.cos(rpy[1])
    z = jnp.zeros_like(sr)
    return GRAVITY * jnp.stack([jnp.stack([z, cp, z]),
                                jnp.stack([-cp * cr, sp * sr, z]),
                                jnp.stack([cp * sr, sp * cr, z])])


def make_ekf(config: EkfConfig = EkfConfig()):
    """Build ``(init, step)`` for a static ``config``.

    ``init(x0, P0) -> EkfState``;
    ``step(state, inputs, params) -> (state, EkfOutputs)`` — pure, jit/vmap/scan-able.
    """
    _check_config(config)

    def init(x0, P0) -> EkfState:
        x0 = jnp.asarray(x0)
        P0 = jnp.asarray(P0, dtype=x0.dtype)
        if x0.shape != (N_STATE,) or P0.shape != (N_STATE, N_STATE):
            raise ConfigError(f"init: expected x0 (15,) and P0 (15, 15), got {x0.shape} and {P0.shape}")
        return EkfState(x0, P0)

    @trailing_batch
    def step(state: EkfState, inp: EkfInputs, params: EkfParams):
        # Leading axes are the state/measurement axes; trailing axes, if any, are
        # a batch of episodes (``run_batch``'s episode-minor layout, see _model).
        x, P = state
        dtype = P.dtype
        nb = P.ndim - 2
        bshape = P.shape[2:]
        dt = jnp.asarray(inp.dt, dtype)

        # 1. predict (F linearised at the prior mean, as robot_localization)
        P = predict_cov(P, x, dt, params.Q)
        x = transition(x, dt)

        # 2. AHRS attitude
        q = jnp.asarray(inp.attitude, dtype)
        att_ok = jnp.all(jnp.isfinite(q), axis=0)
        q = jnp.where(att_ok, q, bcast(jnp.array([1.0, 0.0, 0.0, 0.0], dtype), nb))
        att_meas = jnp.moveaxis(rpy_from_quat(jnp.moveaxis(q, 0, -1)), -1, 0)
        if config.use_attitude:
            x, P, info_att = kalman_update(
                x, P, att_meas - x[ATT], ((I_ATT, None),), params.R_attitude,
                jnp.broadcast_to(att_ok, (3,) + bshape), params.gate_attitude, angle_rows=(0, 1, 2))
        else:
            info_att = _empty_info(dtype, bshape)

        # 3. gyro
        gyro = jnp.asarray(inp.gyro, dtype)
        gyro_ok = ~jnp.any(jnp.isfinite(gyro) & (jnp.abs(gyro) >= params.gyro_limit), axis=0)
        x, P, info_g = kalman_update(
            x, P, gyro - x[RATE], ((I_RATE, None),), params.R_gyro,
            jnp.isfinite(gyro) & gyro_ok, params.gate_gyro)

        # 4. accelerometer
        acc = jnp.asarray(inp.accel, dtype)
        acc_ok = ~jnp.any(jnp.isfinite(acc) & (jnp.abs(acc) >= params.accel_limit), axis=0)
        acc_mask = jnp.isfinite(acc) & acc_ok
        if config.gravity_coupling:
            gb = gravity_body_t(x[ATT])
            G = _gravity_body_jacobian(x[ATT])
            y = acc - (x[ACC] - gb)
            H = ((I_ATT, -G), (I_ACC, None))
        else:
            rpy_g = jnp.where(att_ok, att_meas, x[ATT]) if config.use_attitude else x[ATT]
            a_lin = acc + gravity_body_t(rpy_g)
            y = a_lin - x[ACC]
            H = ((I_ACC, None),)
        x, P, info_a = kalman_update(x, P, y, H, params.R_accel, acc_mask, params.gate_accel)

        # 5. collision pseudo-measurement
        if config.contact == "none":
            info_c = _empty_info(dtype, bshape)
        else:
            N = jnp.asarray(inp.normal, dtype)
            nn = jnp.sum(N * N, axis=0)
            valid = inp.collision & jnp.all(jnp.isfinite(N), axis=0) & (nn > 1e-6)
            N = jnp.where(valid, N, bcast(jnp.array([1.0, 0.0, 0.0], dtype), nb))
            nn = jnp.where(valid, nn, 1.0)
            v = x[VEL]
            if config.contact == "parallel":
                v_par = v - jnp.sum(v * N, axis=0) / nn * N        # eq. (14)
                x, P, info_c = kalman_update(
                    x, P, v_par - v, ((I_VEL, None),), params.R_contact,
                    jnp.broadcast_to(valid, (3,) + bshape), params.gate_contact)
            else:  # "normal": 0 = N̂ᵀ v + ε, ε ~ N(0, σ_n²)
                n_hat = N / jnp.sqrt(nn)
                x, P, info_c = kalman_update(
                    x, P, (-jnp.sum(n_hat * v, axis=0))[None], ((I_VEL, n_hat[None, :]),),
                    jnp.reshape(params.var_normal, (1, 1)), valid[None], params.gate_contact)

        # robot_localization wraps the angles after every correction; nothing in
        # between depends on the branch (trig and wrapped innovations only)
        x = x.at[ATT].set(wrap_angle(x[ATT]))
        d = jnp.diagonal(P, axis1=0, axis2=1)          # (*b, 15)
        ok = (jnp.all(jnp.isfinite(P), axis=(0, 1)) & jnp.all(d > 0, axis=-1)
              & ~(info_att.bad | info_g.bad | info_a.bad | info_c.bad))
        out = EkfOutputs(x=x, P=P if config.store_cov else None, gyro=info_g, accel=info_a,
                         attitude=info_att, contact=info_c, ok=ok)
        return EkfState(x, P), out

    return init, step


def run_filter(config: EkfConfig, params: EkfParams, inputs: EkfInputs, x0, P0):
    """Scan the filter over one episode (``inputs`` with a leading time axis).

    Returns ``(final EkfState, EkfOutputs stacked over time)``.  Batch with
    ``jax.vmap(run_filter, in_axes=(None, None, 0, 0, 0))`` (config static:
    wrap in ``functools.partial`` before ``jax.jit``)."""
    init, step = make_ekf(config)
    state = init(x0, P0)
    return jax.lax.scan(lambda s, u: step(s, u, params), state, inputs)


def run_batch(config: EkfConfig, params: EkfParams, inputs: EkfInputs, x0, P0):
    """Run E episodes at once: ``inputs`` (E, T, ...), ``x0`` (E, 15), ``P0``
    (E, 15, 15) → ``EkfOutputs`` stacked (E, T, ...).  Same numbers as
    ``vmap(run_filter)`` (tested), but the step runs on an episode-minor layout —
    x (15, E), P (15, 15, E) — so that every operation is elementwise over a
    contiguous episode axis; on CPU this is several times faster than ``vmap``
    (docs/ekf.md, "Speed").  Not jitted: wrap it (config static).  Params are
    shared by all episodes (vmap over ``run_filter`` for per-episode params)."""
    _, step = make_ekf(config)
    x0 = jnp.asarray(x0)
    P0 = jnp.asarray(P0, dtype=x0.dtype)
    E = x0.shape[0]
    if x0.shape != (E, N_STATE) or P0.shape != (E, N_STATE, N_STATE):
        raise ConfigError(f"run_batch: expected x0 (E, 15) and P0 (E, 15, 15), got {x0.shape} and {P0.shape}")
    for name, arr in zip(EkfInputs._fields, inputs):
        if jnp.shape(arr)[:1] != (E,) or jnp.ndim(arr) < 2:
            raise ConfigError(f"run_batch: inputs.{name}: expected a leading (E={E}, T) axis pair, "
                              f"got shape {jnp.shape(arr)}")
    to_minor = lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1)      # (E, T, *f) -> (T, *f, E)  # noqa: E731
    state = EkfState(to_minor(x0), to_minor(P0))
    seq = EkfInputs(*(to_minor(a) for a in inputs))
    _, out = jax.lax.scan(lambda s, u: step(s, u, params), state, seq)
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0), out)  # -> (E, T, *f)


def make_inputs(time, gyro, accel, attitude=None, collision=None, normal=None, dtype=None) -> EkfInputs:
    """``EkfInputs`` from per-sample arrays with leading axes (..., T): dt from
    ``time`` (dt = 0 at the first sample), missing attitude → NaN, missing
    collision → none.  numpy in, jax out; ``dtype`` defaults to float64 when x64
    is on, else float32."""
    if dtype is None:
        dtype = jnp.zeros(()).dtype
    time = np.asarray(time, dtype=np.float64)
    dt = np.diff(time, axis=-1, prepend=time[..., :1])
    if np.any(dt < 0):
        raise ConfigError("time: expected non-decreasing sample times")
    shape = time.shape
    if attitude is None:
        attitude = np.full(shape + (4,), np.nan)
    if collision is None:
        collision = np.zeros(shape, bool)
    if normal is None:
        normal = np.zeros(shape + (3,))
    for name, arr, tail in (("gyro", gyro, (3,)), ("accel", accel, (3,)), ("attitude", attitude, (4,)),
                            ("collision", collision, ()), ("normal", normal, (3,))):
        if np.shape(arr) != shape + tail:
            raise ConfigError(f"{name}: expected shape {shape + tail}, got {np.shape(arr)}")
    return EkfInputs(dt=jnp.asarray(dt, dtype), gyro=jnp.asarray(gyro, dtype),
                     accel=jnp.asarray(accel, dtype), attitude=jnp.asarray(attitude, dtype),
                     collision=jnp.asarray(collision, bool), normal=jnp.asarray(normal, dtype))
