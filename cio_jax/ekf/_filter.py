"""The CIO EKF: robot_localization's 15-state EKF, IMU updates and the collision
pseudo-measurements of the paper (14, 15), as ``make_ekf(config) -> (init, step)``.

One step per IMU sample k (time t_k, dt_k = t_k − t_{k−1}, dt_0 = 0):

1. predict by dt_k (``_model``): x⁻ = f(x), P⁻ = F P Fᵀ + dt Q, with
   ``motion="ros"`` (robot_localization: v̇ = a) or ``"rigid"`` (v̇ = a − ω×v);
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
   on the velocity; ``"normal"`` — the 1-D update μ_n = N̂ᵀv + ε, ε ~ N(0, σ_n²);
6. optional wheel odometry (``wheel=True``): z = r·(γ_y + ω_wheel) (forward speed of
   the axle, from the encoders and the gyro, NaN where the caller rejects it: not
   rolling, slip or collision) against h(x) = eᵀv, e the body-frame unit vector
   along the ground perpendicular to the axle (body y), from the attitude estimate;
7. optional ground contact while rolling (``ground=True``, ``inputs.rolling``): the
   paper's rolling-mode constraints (§2, eq. 6: no lateral motion, V_y' = 0, and no
   motion off the ground) as a 2-D pseudo-measurement 0 = (e_yᵀv, n_gᵀv) + ε, e_y
   the axle (body y), n_g = Rᵀe_z the ground normal (level ground), ε ~ N(0, R_ground).

With ``bias=True`` the state has 21 entries (accelerometer bias 15–17, gyro bias
18–20, random walks through Q): the gyro measures ω + b_g, the accelerometer
a − Rᵀg + b_a (gravity coupled through the attitude unless ``gravity_coupling``
is False and an AHRS attitude removes it).

Every update is masked and gated (``_update.kalman_update``): NaN/Inf components
are skipped (robot_localization), a saturated sensor (|component| ≥ limit) skips
its whole 3-vector, a step without a collision is a zero-information update.

``EkfConfig(node=True)`` is robot_localization's *node* instead (``_node_step``):
how ros_filter.cpp feeds the same filter (gravity timing and constant, the
message's quaternion, whole-vector drops, the 1e-9 variance floor, first-message
initialisation, the timer: ``node_schedule``); docs/ekf.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.ekf._model import (
    ACC, ATT, BACC, BGYR, GRAVITY, I_ACC, I_ATT, I_BACC, I_BGYR, I_RATE, I_VEL, MOTION_MODELS, N_STATE,
    N_STATE_BIAS, RATE, ROS_DEFAULT_Q_DIAG, VEL, bcast, gravity_body_quat_t, gravity_body_t, trailing_batch,
    predict_cov, rpy_from_quat, transition, wrap_angle,
)
from cio_jax.ekf._update import UpdateInfo, kalman_update

CONTACT_MODES = ("none", "parallel", "normal")
#: robot_localization's ``gravitational_acceleration`` default (ros_filter.cpp, ROS 1 and ROS 2)
ROS_GRAVITY = 9.80665
#: robot_localization's floor on a measurement variance (``Ekf::correct``)
ROS_MIN_VARIANCE = 1e-9


class EkfConfig(NamedTuple):
    """Static filter configuration (Python values; changing one recompiles).

    contact: ``"none"`` (the IMU-only baseline), ``"normal"`` (default: the 1-D
      update N̂ᵀv = μ_n + ε) or ``"parallel"`` (the paper's 3-D parallel-velocity
      update, eq. 14–15; overconfident: it also shrinks the tangential covariance).
    use_attitude: fuse ``inputs.attitude`` (AHRS quaternion) when finite.
    gravity_coupling: fuse the raw specific force through h(x) = a − Rᵀg (see
      module doc); False is robot_localization's preprocessing.
    store_cov: return P for every step (needed for NEES; off for speed).
    motion: ``"ros"`` (robot_localization's exact model, v̇ = a: parity, deployment,
      YAML export; the library default) or ``"rigid"`` (v̇ = a − ω×v, the body-frame
      rigid-body kinematics; the default of ``cio evaluate``/``evaluation_config``).
    bias: add accelerometer and gyro bias states (21 states; ``Q`` and ``x0`` must be
      21-sized: ``default_params(bias=True)``, ``with_bias_states``).
    wheel: fuse ``inputs.wheel`` (rolling forward speed from the encoders).
    ground: while ``inputs.rolling``, the rolling-contact constraint (no velocity
      along the axle or off the ground).
    node: robot_localization *node* parity (ros_filter.cpp feeding ekf.cpp; needs
      ``motion="ros"``, no bias states, ``gravity_coupling=False``, no wheel or
      ground updates): gravity removed with ``node_gravity`` and with the message's
      quaternion when the sample has one (fused or not), else with the attitude
      the filter had after the previous timer cycle; a non-finite component drops
      its whole 3-vector; measurement variances |σ²| floored at 1e-9; the first
      message initialises the state (orientation when fused, else angular
      velocity, and its covariance block); the timer (``node_frequency``, see
      ``node_schedule``) splits predictions.  docs/ekf.md, "robot_localization's
      node".  ``False`` keeps the filter above bit for bit.
    node_frequency: the node's ``frequency`` [Hz]; 0 = the IMU rate, ticks in
      phase with the samples (one cycle per sample: no schedule needed).
    node_sensor_timeout: ``sensor_timeout`` [s]; 0 = the node's default 1/frequency.
    node_predict_to_current_time: ``predict_to_current_time``.
    node_gravity: ``gravitational_acceleration`` [m/s²] (robot_localization's default).
    """

    contact: str = "normal"
    use_attitude: bool = False
    gravity_coupling: bool = False
    store_cov: bool = True
    motion: str = "ros"
    bias: bool = False
    wheel: bool = False
    ground: bool = False
    node: bool = False
    node_frequency: float = 0.0
    node_sensor_timeout: float = 0.0
    node_predict_to_current_time: bool = False
    node_gravity: float = ROS_GRAVITY

    @property
    def n_state(self) -> int:
        return N_STATE_BIAS if self.bias else N_STATE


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
    # (fields with defaults, so that code building EkfParams by name keeps working)
    normal_mean: jnp.ndarray | None = None   # () μ_n: expected N̂ᵀv at a collision update, m/s (None = 0)
    var_wheel: jnp.ndarray | None = None     # () (m/s)² of the wheel forward-speed update
    gate_wheel: jnp.ndarray | None = None    # () sigmas
    R_ground: jnp.ndarray | None = None      # (2, 2) (m/s)²: (lateral, off-ground) of the rolling constraint
    gate_ground: jnp.ndarray | None = None   # () sigmas


class NodeCarry(NamedTuple):
    """What robot_localization's node carries besides (x, P) (``EkfConfig.node``)."""

    att: jnp.ndarray          # (3,) attitude of the state after the last timer cycle (gravity removal)
    initialized: jnp.ndarray  # () bool: a first measurement has initialised the filter


class EkfState(NamedTuple):
    x: jnp.ndarray  # (n,) n = 15, or 21 with bias states
    P: jnp.ndarray  # (n, n)
    node: NodeCarry | None = None   # EkfConfig.node only


class EkfInputs(NamedTuple):
    """One sample (a leading time axis for ``run_filter``)."""

    dt: jnp.ndarray          # () s since the previous sample (0 for the first)
    gyro: jnp.ndarray        # (3,) rad/s, body
    accel: jnp.ndarray       # (3,) m/s², specific force, body (+9.81 z at hover)
    attitude: jnp.ndarray    # (4,) AHRS quaternion (w, x, y, z) world-from-body, NaN if none
    collision: jnp.ndarray   # () bool: apply the collision pseudo-measurement now
    normal: jnp.ndarray      # (3,) collision normal, body frame (from wall into robot)
    wheel: jnp.ndarray | None = None  # () m/s rolling forward speed r·(γ_y + ω_wheel), NaN = none
    rolling: jnp.ndarray | None = None  # () bool: on the ground (rolling mode), for EkfConfig.ground
    # robot_localization's timer (EkfConfig.node with node_frequency; ``node_schedule``):
    node_pre: jnp.ndarray | None = None   # (K,) s: predictions at empty timer ticks before this sample (0 = none)
    node_dt: jnp.ndarray | None = None    # () s: this sample's prediction (its stamp − the filter's last time)
    node_post: jnp.ndarray | None = None  # () s: predict_to_current_time's prediction after it (0 = none)
    node_tick: jnp.ndarray | None = None  # () bool: a timer cycle ends after this sample (before the next arrives)


class EkfOutputs(NamedTuple):
    x: jnp.ndarray            # (15,) posterior mean
    P: jnp.ndarray | None     # (15, 15) posterior covariance (config.store_cov)
    gyro: UpdateInfo
    accel: UpdateInfo
    attitude: UpdateInfo
    contact: UpdateInfo
    ok: jnp.ndarray           # bool: P finite with a positive diagonal, no non-PD S
    wheel: UpdateInfo | None = None   # config.wheel only
    ground: UpdateInfo | None = None  # config.ground only


def ros_default_Q(dtype=jnp.float64):
    """robot_localization's default process-noise rate, diag(0.05, …, 0.015)."""
    return jnp.diag(jnp.asarray(ROS_DEFAULT_Q_DIAG, dtype=dtype))


#: σ_n of the 1-D normal update: measured, see docs/ekf.md ("Collision updates:
#: what σ_n is") and ``benchmarks/paper_schedules.py --normal-stats``.
NORMAL_STD = 0.7
NORMAL_MEAN = 0.0
#: σ of the rolling-contact constraint (lateral, off-ground) [m/s]: measured, docs/ekf.md
GROUND_STD = (0.01, 0.03)
#: attitude process-noise rate of the bias-state filter [rad²/s] (default_params(bias=True))
BIAS_Q_ATTITUDE = 1e-6
#: default random-walk rates of the bias states: (m/s²)²/s and (rad/s)²/s
ACCEL_BIAS_RW = 1.0e-3
GYRO_BIAS_RW = 1.0e-5


def bias_Q(Q15, dtype=jnp.float64, accel_bias_rw=ACCEL_BIAS_RW, gyro_bias_rw=GYRO_BIAS_RW):
    """The 21×21 process-noise rate: ``Q15`` plus the bias random walks (rates
    σ_rw², in (m/s²)²/s and (rad/s)²/s) on the diagonal."""
    Q = jnp.zeros((N_STATE_BIAS, N_STATE_BIAS), dtype).at[:N_STATE, :N_STATE].set(jnp.asarray(Q15, dtype))
    return (Q.at[BACC, BACC].set(jnp.eye(3, dtype=dtype) * accel_bias_rw**2)
            .at[BGYR, BGYR].set(jnp.eye(3, dtype=dtype) * gyro_bias_rw**2))


def default_params(dtype=jnp.float64, *, Q=None, gyro_std=0.01, accel_std=0.1, attitude_std=0.01,
                   contact_std=0.1, normal_std=NORMAL_STD, normal_mean=NORMAL_MEAN, gate=np.inf,
                   contact_gate=np.inf, gyro_limit=np.inf, accel_limit=np.inf, bias=False,
                   accel_bias_rw=ACCEL_BIAS_RW, gyro_bias_rw=GYRO_BIAS_RW, wheel_std=0.05,
                   wheel_gate=5.0, ground_std=GROUND_STD, ground_gate=np.inf) -> EkfParams:
    """Parameters with robot_localization's default Q and isotropic sensor noise.
    ``bias=True``: Q is 21×21 (``bias_Q``), for ``EkfConfig(bias=True)``, and (when
    ``Q`` is not given) its attitude rate is ``BIAS_Q_ATTITUDE`` instead of
    robot_localization's 0.03–0.06 rad²/s: without an attitude sensor that random
    walk would let the tilt absorb the accelerometer bias (docs/ekf.md)."""
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    eye = jnp.eye(3, dtype=dtype)
    if Q is None:
        Q = ros_default_Q(dtype)
        if bias:   # the attitude integrates the rate state: no extra attitude random walk
            Q = Q.at[ATT, ATT].set(jnp.eye(3, dtype=dtype) * BIAS_Q_ATTITUDE)
    else:
        Q = f(Q)
    if bias and Q.shape == (N_STATE, N_STATE):
        Q = bias_Q(Q, dtype, accel_bias_rw, gyro_bias_rw)
    return EkfParams(
        Q=Q,
        R_gyro=eye * gyro_std**2, R_accel=eye * accel_std**2,
        R_attitude=eye * attitude_std**2, R_contact=eye * contact_std**2,
        var_normal=f(normal_std**2),
        gate_gyro=f(gate), gate_accel=f(gate), gate_attitude=f(gate), gate_contact=f(contact_gate),
        gyro_limit=f(gyro_limit), accel_limit=f(accel_limit),
        normal_mean=f(normal_mean), var_wheel=f(wheel_std**2), gate_wheel=f(wheel_gate),
        R_ground=jnp.diag(f(np.broadcast_to(np.asarray(ground_std, float), (2,)) ** 2)), gate_ground=f(ground_gate),
    )


def _check_config(config: EkfConfig) -> None:
    if not isinstance(config, EkfConfig):
        raise ConfigError(f"config: expected an EkfConfig, got {type(config).__name__}")
    if config.contact not in CONTACT_MODES:
        raise ConfigError(f"EkfConfig.contact: expected one of {CONTACT_MODES}, got {config.contact!r}")
    if config.motion not in MOTION_MODELS:
        raise ConfigError(f"EkfConfig.motion: expected one of {MOTION_MODELS}, got {config.motion!r}")
    for name in ("use_attitude", "gravity_coupling", "store_cov", "bias", "wheel", "ground", "node",
                 "node_predict_to_current_time"):
        if not isinstance(getattr(config, name), bool):
            raise ConfigError(f"EkfConfig.{name}: expected a bool, got {getattr(config, name)!r}")
    for name in ("node_frequency", "node_sensor_timeout", "node_gravity"):
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
            raise ConfigError(f"EkfConfig.{name}: expected a finite number >= 0, got {v!r}")
    if config.node:
        if config.node_gravity <= 0:
            raise ConfigError(f"EkfConfig.node_gravity: expected > 0 m/s², got {config.node_gravity!r}")
        for name, want in (("motion", "ros"), ("bias", False), ("gravity_coupling", False), ("wheel", False),
                           ("ground", False)):
            if getattr(config, name) != want:
                raise ConfigError(f"EkfConfig.{name}: robot_localization's node (node=True) needs {name}={want!r}, "
                                  f"got {getattr(config, name)!r}")


def node_carry(config: EkfConfig, x0):
    """The ``EkfState.node`` a run starts with (``None`` unless ``config.node``):
    x0 laid out (n, *b); the attitude for gravity removal is x0's until the first
    timer cycle, the filter uninitialised."""
    if not config.node:
        return None
    x0 = jnp.asarray(x0)
    return NodeCarry(att=x0[ATT], initialized=jnp.zeros(x0.shape[1:], bool))


def imu_only(config: EkfConfig) -> EkfConfig:
    """The IMU-only baseline: the same filter without contact updates, wheel
    odometry or the ground constraint (the paper's comparison)."""
    return config._replace(contact="none", wheel=False, ground=False)


def _empty_info(dtype, bshape=()):
    z = jnp.zeros(bshape, dtype)
    f = jnp.zeros(bshape, bool)
    return UpdateInfo(nis=z, dof=z, accepted=f, bad=f, logdet=z)


@trailing_batch
def _forward_axis(rpy):
    """Body-frame unit vector along level ground, perpendicular to the axle
    (body y): e ∝ e_y × (Rᵀ e_z) = (cos p cos r, 0, sin p).  Treated as known at the
    current estimate (its attitude derivative multiplies the velocity across the
    ground plane, ~0 while rolling)."""
    cr, sp, cp = jnp.cos(rpy[0]), jnp.sin(rpy[1]), jnp.cos(rpy[1])
    ex = cp * cr
    nrm = jnp.sqrt(ex * ex + sp * sp)
    return jnp.stack([ex / nrm, jnp.zeros_like(ex), sp / nrm])


@trailing_batch
def _gravity_body_jacobian(rpy):
    """∂(Rᵀg)/∂rpy for Rᵀg = g (sin p, −cos p sin r, −cos p cos r); rpy (3, *b)."""
    sr, cr, sp, cp = jnp.sin(rpy[0]), jnp.cos(rpy[0]), jnp.sin(rpy[1]), jnp.cos(rpy[1])
    z = jnp.zeros_like(sr)
    return GRAVITY * jnp.stack([jnp.stack([z, cp, z]),
                                jnp.stack([-cp * cr, sp * sr, z]),
                                jnp.stack([cp * sr, sp * cr, z])])


def _contact_update(config, x, P, inp, params, dtype, nb, bshape):
    """Step 5: the collision pseudo-measurement (``config.contact``)."""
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
        else:  # "normal": μ_n = N̂ᵀ v + ε, ε ~ N(0, σ_n²)
            n_hat = N / jnp.sqrt(nn)
            mu = 0.0 if params.normal_mean is None else params.normal_mean
            x, P, info_c = kalman_update(
                x, P, (mu - jnp.sum(n_hat * v, axis=0))[None], ((I_VEL, n_hat[None, :]),),
                jnp.reshape(params.var_normal, (1, 1)), valid[None], params.gate_contact)
    return x, P, info_c


def make_ekf(config: EkfConfig = EkfConfig()):
    """Build ``(init, step)`` for a static ``config``.

    ``init(x0, P0) -> EkfState``;
    ``step(state, inputs, params) -> (state, EkfOutputs)`` — pure, jit/vmap/scan-able.
    """
    _check_config(config)

    n = config.n_state

    def init(x0, P0) -> EkfState:
        x0 = jnp.asarray(x0)
        P0 = jnp.asarray(P0, dtype=x0.dtype)
        if x0.shape != (n,) or P0.shape != (n, n):
            raise ConfigError(f"init: expected x0 ({n},) and P0 ({n}, {n}) (EkfConfig.bias={config.bias}), "
                              f"got {x0.shape} and {P0.shape}")
        return EkfState(x0, P0, node_carry(config, x0))

    if config.node:
        return init, _node_step(config)

    @trailing_batch
    def step(state: EkfState, inp: EkfInputs, params: EkfParams):
        # Leading axes are the state/measurement axes; trailing axes, if any, are
        # a batch of episodes (``run_batch``'s episode-minor layout, see _model).
        x, P = state.x, state.P
        dtype = P.dtype
        nb = P.ndim - 2
        bshape = P.shape[2:]
        dt = jnp.asarray(inp.dt, dtype)
        if P.shape[:2] != (n, n) or params.Q.shape != (n, n):
            raise ConfigError(f"EkfConfig.bias={config.bias} needs a {n}-state filter: got P {P.shape[:2]}, "
                              f"params.Q {params.Q.shape} (default_params(bias=...))")

        # 1. predict (F linearised at the prior mean, as robot_localization)
        P = predict_cov(P, x, dt, params.Q, config.motion)
        x = transition(x, dt, config.motion)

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
        if config.bias:
            y_g, H_g = gyro - x[RATE] - x[BGYR], ((I_RATE, None), (I_BGYR, None))
        else:
            y_g, H_g = gyro - x[RATE], ((I_RATE, None),)
        x, P, info_g = kalman_update(x, P, y_g, H_g, params.R_gyro, jnp.isfinite(gyro) & gyro_ok, params.gate_gyro)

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
        if config.bias:
            y = y - x[BACC]
            H = H + ((I_BACC, None),)
        x, P, info_a = kalman_update(x, P, y, H, params.R_accel, acc_mask, params.gate_accel)

        # 5. collision pseudo-measurement
        x, P, info_c = _contact_update(config, x, P, inp, params, dtype, nb, bshape)

        # 6. wheel odometry (rolling): forward speed of the axle along the ground
        info_w = None
        if config.wheel:
            if inp.wheel is None or params.var_wheel is None or params.gate_wheel is None:
                raise ConfigError("EkfConfig.wheel=True needs inputs.wheel (make_inputs(wheel=...)) and "
                                  "params.var_wheel, params.gate_wheel (default_params)")
            e = _forward_axis(x[ATT])
            z = jnp.asarray(inp.wheel, dtype)
            x, P, info_w = kalman_update(
                x, P, (z - jnp.sum(e * x[VEL], axis=0))[None], ((I_VEL, e[None, :]),),
                jnp.reshape(params.var_wheel, (1, 1)), jnp.isfinite(z)[None], params.gate_wheel)

        # 7. rolling contact with the ground
        info_gr = None
        if config.ground:
            if inp.rolling is None or params.R_ground is None or params.gate_ground is None:
                raise ConfigError("EkfConfig.ground=True needs inputs.rolling (make_inputs(rolling=...)) and "
                                  "params.R_ground, params.gate_ground (default_params)")
            rpy = x[ATT]
            sr, cr, sp, cp = jnp.sin(rpy[0]), jnp.cos(rpy[0]), jnp.sin(rpy[1]), jnp.cos(rpy[1])
            z0 = jnp.zeros_like(sr)
            Mg = jnp.stack([jnp.stack([z0, z0 + 1.0, z0]), jnp.stack([-sp, cp * sr, cp * cr])])   # (2, 3, *b)
            v = x[VEL]
            yg = -jnp.stack([v[1], jnp.sum(Mg[1] * v, axis=0)])
            roll_ok = jnp.asarray(inp.rolling, bool)
            x, P, info_gr = kalman_update(x, P, yg, ((I_VEL, Mg),), params.R_ground,
                                          jnp.broadcast_to(roll_ok, (2,) + bshape), params.gate_ground)

        # robot_localization wraps the angles after every correction; nothing in
        # between depends on the branch (trig and wrapped innovations only)
        x = x.at[ATT].set(wrap_angle(x[ATT]))
        d = jnp.diagonal(P, axis1=0, axis2=1)          # (*b, n)
        bad = info_att.bad | info_g.bad | info_a.bad | info_c.bad
        for extra in (info_w, info_gr):
            if extra is not None:
                bad = bad | extra.bad
        ok = jnp.all(jnp.isfinite(P), axis=(0, 1)) & jnp.all(d > 0, axis=-1) & ~bad
        out = EkfOutputs(x=x, P=P if config.store_cov else None, gyro=info_g, accel=info_a,
                         attitude=info_att, contact=info_c, ok=ok, wheel=info_w,
                         ground=info_gr)
        return EkfState(x, P), out

    return init, step


def _predict_if(x, P, dt, do, params):
    """robot_localization's prediction by ``dt`` where ``do`` (per episode), else
    (x, P) bit for bit."""
    Pn = predict_cov(P, x, dt, params.Q, "ros")
    xn = transition(x, dt, "ros")
    return jnp.where(do, xn, x), jnp.where(do, Pn, P)


def _floor_variances(R):
    """``Ekf::correct``'s guard on a measurement covariance: each variance (the
    diagonal) replaced by its absolute value, then raised to 1e-9 if below it;
    off-diagonal terms untouched."""
    d = jnp.abs(jnp.diagonal(R))
    d = jnp.where(d < ROS_MIN_VARIANCE, ROS_MIN_VARIANCE, d)
    return R.at[jnp.diag_indices(R.shape[0])].set(d)


def _node_step(config: EkfConfig):
    """The step of robot_localization's node (``EkfConfig.node``), one IMU
    message per step.  What ros_filter.cpp does, in order:

    0. timer cycles between the previous message and this one that found the
       queue empty: with ``predict_to_current_time``, or when the time since the
       filter's last measurement reached ``sensor_timeout``, the filter predicts to
       the tick (``inputs.node_pre``);
    1. at arrival (``imuCallback``): the orientation part (if fused and present),
       the angular-velocity part and the acceleration part are prepared with the
       state of the last timer cycle (``getState()``): gravity g·Rᵀe_z is removed
       with the message's quaternion when it has one, fused or not, else with that
       state's roll, pitch and yaw; the frame transform (identity here) turns a
       non-finite component into NaN in all three;
    2. at the timer cycle that processes it (``integrateMeasurements``): predict by
       the stamp minus the filter's last time (``inputs.node_dt``, default ``dt``),
       then correct with each part (``Ekf::correct``: variances |σ²| floored at
       1e-9, NaN/Inf components skipped); the very first part processed
       initialises the filter instead (``FilterBase::processMeasurement``: its
       components and their covariance block copied into x and P);
    3. the cycle ends (``inputs.node_tick``, default every sample), after
       ``predict_to_current_time``'s prediction (``inputs.node_post``); the state
       then is what the next messages' callbacks see.

    Parts of one message share a stamp and are popped from the node's priority
    queue in push order when the cycle holds one message; with several messages
    per cycle libstdc++'s heap pops them in another order, which with this model
    changes only rounding (the rotation and translation blocks of P stay
    uncorrelated, so the three selection updates commute; docs/ekf.md).
    """
    g = float(config.node_gravity)
    n = config.n_state

    @trailing_batch
    def step(state: EkfState, inp: EkfInputs, params: EkfParams):
        x, P, nc = state.x, state.P, state.node
        if nc is None:
            raise ConfigError("EkfConfig.node=True: the state has no node carry (start from init(x0, P0) or "
                              "EkfState(x0, P0, node_carry(config, x0)))")
        dtype = P.dtype
        nb = P.ndim - 2
        bshape = P.shape[2:]
        if P.shape[:2] != (n, n) or params.Q.shape != (n, n):
            raise ConfigError(f"EkfConfig.node needs a {n}-state filter: got P {P.shape[:2]}, params.Q "
                              f"{params.Q.shape}")
        if config.node_frequency > 0 and inp.node_dt is None:
            raise ConfigError(f"EkfConfig.node_frequency={config.node_frequency:g}: the inputs need the timer's "
                              "schedule (with_node_schedule(config, inputs) before jit)")
        initialized, att_g = nc.initialized, nc.att

        # 0. empty timer cycles before this message arrives
        if inp.node_pre is not None and inp.node_pre.shape[0] > 0:
            pre = jnp.asarray(inp.node_pre, dtype)
            for i in range(pre.shape[0]):
                x, P = _predict_if(x, P, pre[i], initialized & (pre[i] > 0), params)
            att_g = jnp.where(initialized & jnp.any(pre > 0, axis=0), x[ATT], att_g)

        # 1. the message as the callbacks prepare it
        q = jnp.asarray(inp.attitude, dtype)
        att_ok = jnp.all(jnp.isfinite(q), axis=0)   # no orientation = orientation_covariance[0] = -1
        q = jnp.where(att_ok, q, bcast(jnp.array([1.0, 0.0, 0.0, 0.0], dtype), nb))
        att_meas = jnp.moveaxis(rpy_from_quat(jnp.moveaxis(q, 0, -1)), -1, 0)
        gyro = jnp.asarray(inp.gyro, dtype)
        gyro_ok = (jnp.all(jnp.isfinite(gyro), axis=0)
                   & ~jnp.any(jnp.isfinite(gyro) & (jnp.abs(gyro) >= params.gyro_limit), axis=0))
        acc = jnp.asarray(inp.accel, dtype)
        a_lin = acc + jnp.where(att_ok, gravity_body_quat_t(q, g), gravity_body_t(att_g, g))
        acc_ok = (jnp.all(jnp.isfinite(a_lin), axis=0)
                  & ~jnp.any(jnp.isfinite(acc) & (jnp.abs(acc) >= params.accel_limit), axis=0))

        # 2. the timer cycle: predict to the stamp, then the parts
        d = jnp.asarray(inp.dt if inp.node_dt is None else inp.node_dt, dtype)
        x, P = _predict_if(x, P, d, initialized & (d > 0), params)
        if config.use_attitude:
            first = ~initialized & att_ok
            x = x.at[ATT].set(jnp.where(first, att_meas, x[ATT]))
            P = P.at[ATT, ATT].set(jnp.where(first, bcast(jnp.asarray(params.R_attitude, dtype), nb), P[ATT, ATT]))
            x, P, info_att = kalman_update(
                x, P, att_meas - x[ATT], ((I_ATT, None),), _floor_variances(params.R_attitude),
                jnp.broadcast_to(att_ok & ~first, (3,) + bshape), params.gate_attitude, angle_rows=(0, 1, 2))
            initialized = initialized | first
        else:
            info_att = _empty_info(dtype, bshape)
        first = ~initialized
        x = x.at[RATE].set(jnp.where(first, gyro, x[RATE]))
        P = P.at[RATE, RATE].set(jnp.where(first, bcast(jnp.asarray(params.R_gyro, dtype), nb), P[RATE, RATE]))
        x, P, info_g = kalman_update(x, P, gyro - x[RATE], ((I_RATE, None),), _floor_variances(params.R_gyro),
                                     jnp.broadcast_to(gyro_ok & ~first, (3,) + bshape), params.gate_gyro)
        initialized = jnp.ones(bshape, bool)
        x, P, info_a = kalman_update(x, P, a_lin - x[ACC], ((I_ACC, None),), _floor_variances(params.R_accel),
                                     jnp.broadcast_to(acc_ok, (3,) + bshape), params.gate_accel)
        # the CIO collision update (not a node input: docs/ekf.md)
        x, P, info_c = _contact_update(config, x, P, inp, params, dtype, nb, bshape)
        x = x.at[ATT].set(wrap_angle(x[ATT]))

        # 3. end of the cycle
        tick = jnp.ones(bshape, bool) if inp.node_tick is None else jnp.asarray(inp.node_tick, bool)
        if inp.node_post is not None:
            dp = jnp.asarray(inp.node_post, dtype)
            x, P = _predict_if(x, P, dp, tick & (dp > 0), params)
        att_g = jnp.where(tick, x[ATT], att_g)

        dg = jnp.diagonal(P, axis1=0, axis2=1)
        bad = info_att.bad | info_g.bad | info_a.bad | info_c.bad
        ok = (jnp.all(jnp.isfinite(P), axis=(0, 1)) & jnp.all(dg > 0, axis=-1) & ~bad
              & jnp.all(jnp.isfinite(x), axis=0))
        out = EkfOutputs(x=x, P=P if config.store_cov else None, gyro=info_g, accel=info_a,
                         attitude=info_att, contact=info_c, ok=ok)
        return EkfState(x, P, NodeCarry(att_g, initialized)), out

    return step


#: the tolerance [s] within which a stamp counts as at a timer tick (in phase)
NODE_TICK_TOL = 1e-9


def node_schedule(time, frequency: float, *, sensor_timeout: float = 0.0,
                  predict_to_current_time: bool = False) -> dict:
    """robot_localization's timer against the IMU stamps ``time`` (..., T) [s]:
    ticks at t₀ + j/``frequency`` (phase: the first tick at the first stamp;
    a message arrives at its stamp, before a tick at the same time, within
    ``NODE_TICK_TOL``).  Each tick processes the messages that arrived since the
    last one; a tick that finds none predicts to itself when
    ``predict_to_current_time`` or when the time since the filter's last
    measurement is at least ``sensor_timeout`` (0: 1/frequency, the node's
    default); ``predict_to_current_time`` also predicts to the tick after the
    messages.  Returns the ``EkfInputs`` fields ``node_pre`` (..., T, K),
    ``node_dt``, ``node_post``, ``node_tick`` (..., T) as numpy arrays."""
    time = np.asarray(time, np.float64)
    f = float(frequency)
    if not (np.isfinite(f) and f > 0):
        raise ConfigError(f"frequency: expected a finite number > 0 Hz, got {frequency!r}")
    timeout = float(sensor_timeout) if sensor_timeout else 1.0 / f
    if not (np.isfinite(timeout) and timeout > 0):
        raise ConfigError(f"sensor_timeout: expected a finite number > 0 s, got {sensor_timeout!r}")
    if time.ndim == 0 or time.shape[-1] == 0:
        raise ConfigError("time: expected at least one sample")
    flat = time.reshape(-1, time.shape[-1])
    T = flat.shape[1]
    if np.any(np.diff(flat, axis=-1) < 0) or not np.all(np.isfinite(flat)):
        raise ConfigError("time: expected finite, non-decreasing sample times")
    tol = NODE_TICK_TOL
    period = 1.0 / f
    pres, dts, posts, ticks = [], [], [], []
    for t in flat:
        pre = [[] for _ in range(T)]
        dt_k = np.zeros(T)
        post = np.zeros(T)
        tick = np.zeros(T, bool)
        last = None
        k = 0
        j = 0
        t0 = t[0]
        while k < T:
            Tj = t0 + j * period
            if t[k] <= Tj + tol:           # this tick processes the messages that arrived
                while k < T and t[k] <= Tj + tol:
                    dt_k[k] = 0.0 if last is None else max(t[k] - last, 0.0)
                    last = t[k] if last is None else max(last, t[k])
                    k += 1
                tick[k - 1] = True
                if predict_to_current_time and Tj - last > tol:
                    post[k - 1] = Tj - last
                    last = Tj
            elif last is not None:            # an empty tick
                dl = Tj - last
                if (predict_to_current_time or dl >= timeout - tol) and dl > tol:
                    pre[k].append(dl)
                    last = Tj
            j += 1
        pres.append(pre)
        dts.append(dt_k)
        posts.append(post)
        ticks.append(tick)
    K = max((len(p) for pre in pres for p in pre), default=0)
    pre_arr = np.zeros((flat.shape[0], T, K))
    for e, pre in enumerate(pres):
        for k, p in enumerate(pre):
            pre_arr[e, k, :len(p)] = p
    shape = time.shape
    return {"node_pre": pre_arr.reshape(shape + (K,)), "node_dt": np.stack(dts).reshape(shape),
            "node_post": np.stack(posts).reshape(shape), "node_tick": np.stack(ticks).reshape(shape)}


def with_node_schedule(config: EkfConfig, inputs: EkfInputs, time=None) -> EkfInputs:
    """``inputs`` with the node's timer fields for ``config`` (``node_schedule``):
    unchanged unless ``config.node`` with ``node_frequency > 0``.  ``time``
    (..., T) defaults to the cumulative sum of ``inputs.dt`` (concrete arrays:
    call it outside ``jit``)."""
    if not (config.node and config.node_frequency > 0):
        return inputs
    if time is None:
        try:
            dt = np.asarray(inputs.dt, np.float64)
        except jax.errors.TracerArrayConversionError:
            raise ConfigError("with_node_schedule: needs concrete inputs (call it outside jit)") from None
        time = np.cumsum(dt, axis=-1)
    t = np.asarray(time, np.float64)
    sch = node_schedule(t, config.node_frequency, sensor_timeout=config.node_sensor_timeout,
                        predict_to_current_time=config.node_predict_to_current_time)
    dtype = jnp.asarray(inputs.dt).dtype
    return inputs._replace(node_pre=jnp.asarray(sch["node_pre"], dtype), node_dt=jnp.asarray(sch["node_dt"], dtype),
                           node_post=jnp.asarray(sch["node_post"], dtype),
                           node_tick=jnp.asarray(sch["node_tick"], bool))



def run_filter(config: EkfConfig, params: EkfParams, inputs: EkfInputs, x0, P0):
    """Scan the filter over one episode (``inputs`` with a leading time axis).

    Returns ``(final EkfState, EkfOutputs stacked over time)``.  Batch with
    ``jax.vmap(run_filter, in_axes=(None, None, 0, 0, 0))`` (config static:
    wrap in ``functools.partial`` before ``jax.jit``)."""
    init, step = make_ekf(config)
    state = init(x0, P0)
    if config.node and config.node_frequency > 0 and inputs.node_dt is None:
        inputs = with_node_schedule(config, inputs)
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
    if config.node and config.node_frequency > 0 and inputs.node_dt is None:
        inputs = with_node_schedule(config, inputs)
    E = x0.shape[0]
    n = config.n_state
    if x0.shape != (E, n) or P0.shape != (E, n, n):
        raise ConfigError(f"run_batch: expected x0 (E, {n}) and P0 (E, {n}, {n}) (EkfConfig.bias={config.bias}), "
                          f"got {x0.shape} and {P0.shape}")
    for name, arr in zip(EkfInputs._fields, inputs):
        if arr is None:
            continue
        if jnp.shape(arr)[:1] != (E,) or jnp.ndim(arr) < 2:
            raise ConfigError(f"run_batch: inputs.{name}: expected a leading (E={E}, T) axis pair, "
                              f"got shape {jnp.shape(arr)}")
    to_minor = lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1)      # (E, T, *f) -> (T, *f, E)  # noqa: E731
    state = EkfState(to_minor(x0), to_minor(P0), node_carry(config, to_minor(x0)))
    seq = EkfInputs(*(None if a is None else to_minor(a) for a in inputs))
    _, out = jax.lax.scan(lambda s, u: step(s, u, params), state, seq)
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0), out)  # -> (E, T, *f)


def make_inputs(time, gyro, accel, attitude=None, collision=None, normal=None, dtype=None,
                wheel=None, rolling=None) -> EkfInputs:
    """``EkfInputs`` from per-sample arrays with leading axes (..., T): dt from
    ``time`` (dt = 0 at the first sample), missing attitude → NaN, missing
    collision → none, ``wheel`` (..., T) forward speed [m/s] (NaN = no update;
    None: no wheel field, for ``EkfConfig(wheel=False)``), ``rolling`` (..., T) bool
    (on the ground, for ``EkfConfig(ground=True)``).  numpy in, jax out;
    ``dtype`` defaults to float64 when x64 is on, else float32."""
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
    for name, arr in (("wheel", wheel), ("rolling", rolling)):
        if arr is not None and np.shape(arr) != shape:
            raise ConfigError(f"{name}: expected shape {shape}, got {np.shape(arr)}")
    return EkfInputs(dt=jnp.asarray(dt, dtype), gyro=jnp.asarray(gyro, dtype),
                     accel=jnp.asarray(accel, dtype), attitude=jnp.asarray(attitude, dtype),
                     collision=jnp.asarray(collision, bool), normal=jnp.asarray(normal, dtype),
                     wheel=None if wheel is None else jnp.asarray(wheel, dtype),
                     rolling=None if rolling is None else jnp.asarray(rolling, bool))
