"""The EKF's types and parameters: ``EkfConfig`` (static), ``EkfParams`` (traced),
the state, inputs and outputs of a step, robot_localization's defaults and the
measured noise figures of docs/ekf.md, and ``make_inputs``."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.ekf._model import ATT, BACC, BGYR, MOTION_MODELS, N_STATE, N_STATE_BIAS, ROS_DEFAULT_Q_DIAG
from cio_jax.ekf._update import UpdateInfo

CONTACT_MODES = ("none", "parallel", "normal")
#: robot_localization's ``gravitational_acceleration`` default (ros_filter.cpp, ROS 1 and ROS 2)
ROS_GRAVITY = 9.80665
#: robot_localization's floor on a measurement variance (``Ekf::correct``)
ROS_MIN_VARIANCE = 1e-9


@dataclasses.dataclass(frozen=True)
class EkfConfig:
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
    """The filter's state: mean, covariance and (node parity) the node's carry."""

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
    """What one step returns: the posterior, each update's ``UpdateInfo``, a health flag."""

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
    """robot_localization's default process-noise rate, diag(0.05, …, 0.015).

    Args:
        dtype: the array dtype.

    Returns:
        The (15, 15) diagonal rate Q (P⁻ += dt Q).
    """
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
    """The 21×21 process-noise rate of the filter with bias states.

    Args:
        Q15: the (15, 15) rate of the pose, velocity, rate and acceleration states.
        dtype: the array dtype.
        accel_bias_rw: the accelerometer bias random walk σ_rw [m/s²/√s].
        gyro_bias_rw: the gyro bias random walk σ_rw [rad/s/√s].

    Returns:
        (21, 21): ``Q15`` with σ_rw² on the diagonal of the bias blocks.
    """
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
    walk would let the tilt absorb the accelerometer bias (docs/ekf.md).

    Args:
        dtype: the array dtype.
        Q: the process-noise rate (15 or 21 square); default robot_localization's.
        gyro_std, accel_std, attitude_std: σ of the gyro [rad/s], accelerometer
            [m/s²] and AHRS attitude [rad] (per axis).
        contact_std: σ of the parallel collision update [m/s].
        normal_std, normal_mean: σ_n and μ_n of the 1-D normal update [m/s].
        gate, contact_gate: the IMU/attitude and the collision gates [sigmas]; inf = none.
        gyro_limit, accel_limit: the sensors' range (|component| ≥ limit: saturated).
        bias: 21 states (``EkfConfig(bias=True)``).
        accel_bias_rw, gyro_bias_rw: the bias random walks (see ``bias_Q``).
        wheel_std, wheel_gate: σ [m/s] and gate of the wheel forward-speed update.
        ground_std, ground_gate: σ (lateral, off-ground) [m/s] and gate of the
            rolling-contact constraint.

    Returns:
        The ``EkfParams``.
    """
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


def check_config(config: EkfConfig) -> None:
    if not isinstance(config, EkfConfig):
        raise ConfigError(f"config: expected an EkfConfig, got {type(config).__name__}")
    if config.contact not in CONTACT_MODES:
        raise ConfigError(f"expected one of {CONTACT_MODES}, got {config.contact!r}", field="EkfConfig.contact")
    if config.motion not in MOTION_MODELS:
        raise ConfigError(f"expected one of {MOTION_MODELS}, got {config.motion!r}", field="EkfConfig.motion")
    for name in ("use_attitude", "gravity_coupling", "store_cov", "bias", "wheel", "ground", "node",
                 "node_predict_to_current_time"):
        if not isinstance(getattr(config, name), bool):
            raise ConfigError(f"expected a bool, got {getattr(config, name)!r}", field=f"EkfConfig.{name}")
    for name in ("node_frequency", "node_sensor_timeout", "node_gravity"):
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
            raise ConfigError(f"expected a finite number >= 0, got {v!r}", field=f"EkfConfig.{name}")
    if config.node:
        if config.node_gravity <= 0:
            raise ConfigError(f"expected > 0 m/s², got {config.node_gravity!r}", field="EkfConfig.node_gravity")
        for name, want in (("motion", "ros"), ("bias", False), ("gravity_coupling", False), ("wheel", False),
                           ("ground", False)):
            if getattr(config, name) != want:
                raise ConfigError(f"EkfConfig.{name}: robot_localization's node (node=True) needs {name}={want!r}, "
                                  f"got {getattr(config, name)!r}")


def node_carry(config: EkfConfig, x0):
    """The ``EkfState.node`` a run starts with: the attitude for gravity removal
    is x0's until the first timer cycle, the filter uninitialised.

    Args:
        config: the filter's configuration.
        x0: the initial state, laid out (n, *batch).

    Returns:
        A ``NodeCarry``, or None unless ``config.node``.
    """
    if not config.node:
        return None
    x0 = jnp.asarray(x0)
    return NodeCarry(att=x0[ATT], initialized=jnp.zeros(x0.shape[1:], bool))


def imu_only(config: EkfConfig) -> EkfConfig:
    """The IMU-only baseline of a configuration (the paper's comparison).

    Args:
        config: a filter configuration.

    Returns:
        The same configuration without contact updates, wheel odometry or the
        ground constraint.
    """
    return dataclasses.replace(config, contact="none", wheel=False, ground=False)


def make_inputs(time, gyro, accel, attitude=None, collision=None, normal=None, dtype=None,
                wheel=None, rolling=None) -> EkfInputs:
    """``EkfInputs`` from per-sample arrays with leading axes (..., T).

    numpy in, jax out.

    Args:
        time: (..., T) sample times [s]; dt = 0 at the first sample.
        gyro, accel: (..., T, 3) rate [rad/s] and specific force [m/s²], body frame.
        attitude: (..., T, 4) AHRS quaternion (w, x, y, z); None: NaN (no attitude).
        collision: (..., T) bool; None: no collision.
        normal: (..., T, 3) collision normal, body frame; None: zeros.
        dtype: the array dtype; default float64 when x64 is on, else float32.
        wheel: (..., T) forward speed [m/s] (NaN = no update); None: no wheel field,
            for ``EkfConfig(wheel=False)``.
        rolling: (..., T) bool, on the ground, for ``EkfConfig(ground=True)``.

    Returns:
        The ``EkfInputs`` (leading axes as given).

    Raises:
        ConfigError: decreasing times or a shape that does not match ``time``.
    """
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
