"""The strapdown INS's types and parameters: ``InsConfig`` (static), ``InsParams``
(traced), the state, inputs and outputs of a step, the state layout, the measured
defaults of docs/ekf.md ("The strapdown INS"), ``make_ins_inputs`` and
``decimate_aid``."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.ekf._config import GROUND_STD, NORMAL_STD  # the measured σ_n, σ_ground (docs/ekf.md)
from cio_jax.ekf._update import UpdateInfo
from cio_jax.sensors import SensorParams


N_NOMINAL = 16
N_ERROR = 15
XP, XV, XQ, XBA, XBG = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 16)
EP, EV, ETH, EBA, EBG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
I_EP, I_EV, I_ETH, I_EBA, I_EBG = 0, 3, 6, 9, 12
ERROR_NAMES = ("dpx", "dpy", "dpz", "dvx", "dvy", "dvz", "dthx", "dthy", "dthz",
               "dbax", "dbay", "dbaz", "dbgx", "dbgy", "dbgz")
CONTACT_MODES_INS = ("none", "normal")
AID_MODES = ("none", "tilt", "tilt+heading")
#: the rotor-drag measurement's modes (``InsConfig.drag``; ``_drag``)
DRAG_MODES = ("none", "still-air", "wind")
#: its innovation gate [sigmas] (PX4 EKF2's EKF2_DRAG_GATE default)
DRAG_GATE = 5.0
#: σ of the drag model's residual beyond the IMU's white noise [m/s²], per sample
#: (vibration, the unmodelled hub velocity ω × r, rotor-speed and attitude transients;
#: measured: docs/ekf.md, "Rotor drag as a velocity aid")
DRAG_MODEL_STD = 0.05
#: the wind states (``InsConfig(drag="wind")``): prior σ [m/s] and random walk [m/s/√s]
#: (PX4 EKF2's EKF2_WIND_NSD default 0.05 m/s²/√Hz)
WIND_PRIOR_STD = 2.0
WIND_RW = 0.05
#: the nominal state's quaternion and velocity slices (public names)
INS_QUAT, INS_VEL = XQ, XV



@dataclasses.dataclass(frozen=True)
class InsConfig:
    """Static INS configuration (Python values; changing one recompiles).

    contact: ``"normal"`` (the 1-D collision update) or ``"none"`` (IMU only).
    wheel: fuse ``inputs.wheel`` (rolling forward speed).
    ground: while ``inputs.rolling``, the rolling-contact constraint.
    aid: ``"none"``, ``"tilt"`` or ``"tilt+heading"``: fuse ``inputs.attitude``
      (AHRS quaternion; NaN where none — decimate it to the aid rate, see
      ``decimate_aid``).
    zupt: zero-velocity updates where ``inputs.zupt`` (the pre-mission rest).
    drag: ``"none"``, ``"still-air"`` or ``"wind"``: the rotor-drag measurement on the
      body x, y specific force where ``inputs.drag_mu`` is finite (``_drag``; docs/ekf.md,
      "Rotor drag as a velocity aid"); ``"wind"`` adds two error states (world x, y wind,
      a random walk: x 18 numbers, P 17×17).
    store_cov: return the full 15×15 P for every step (the body-velocity
      covariance is always returned).
    """

    contact: str = "normal"
    wheel: bool = False
    ground: bool = False
    aid: str = "none"
    zupt: bool = True
    store_cov: bool = False
    drag: str = "none"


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
    # the drag measurement (``InsConfig.drag``; None: not set, read only with drag on)
    drag_body: jnp.ndarray = None      # (2,) 1/m: ½ρ(C_d A)/m_t on body x, y
    drag_mu_scale: jnp.ndarray = None  # (): factor on inputs.drag_mu (1)
    var_drag: jnp.ndarray = None       # () (m/s²)²: model/vibration variance beyond the white noise
    gate_drag: jnp.ndarray = None      # ()
    wind_rw: jnp.ndarray = None        # () m/s/√s: the wind states' random walk (drag="wind")
    drag_thrust_axis: jnp.ndarray = None  # (2,): the thrust axis's body x, y per unit z (None: no term)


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
    drag_mu: jnp.ndarray = None  # () 1/s: μ of the drag measurement, NaN = none (free flight only)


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
    drag: UpdateInfo | None = None   # the drag measurement (config.drag)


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
                       held_accel_std=5.0, held_gyro_std=0.5, drag_body=(0.0, 0.0), drag_mu_scale=1.0,
                       drag_std=DRAG_MODEL_STD, drag_gate=DRAG_GATE, wind_rw=WIND_RW,
                       drag_thrust_axis=None) -> InsParams:
    """INS parameters: the IMU's noise and the measured σ of the EKF family.

    Args:
        dtype: the array dtype.
        sensor_params: a ``cio_jax.sensors.SensorParams`` (noise densities, bias
            random walks); default the simulator's default IMU.
        normal_std, normal_mean: σ_n and μ_n (flying impacts) of the collision update [m/s].
        contact_gate: its gate [sigmas]; inf = none.
        wheel_std, wheel_gate: σ [m/s] and gate of the wheel forward-speed update.
        ground_std, ground_gate: σ (lateral, off-ground) [m/s] and gate of the
            rolling-contact constraint.
        aid_tilt_std, aid_yaw_std, aid_gate: σ [rad] and gate of the AHRS aid.
        zupt_std, zupt_gate: σ [m/s] and gate of the zero-velocity update.
        accel_limit, gyro_limit: the sensors' range (a sample at it is held).
        held_accel_std, held_gyro_std: the input σ added to a held sample.
        drag_body: ½ρ(C_d A)/m_t on body x, y [1/m] of the drag measurement
            (``drag_body_per_mass(vehicle_params)``).
        drag_mu_scale: a factor on its μ input (1).
        drag_std: σ of its model and vibration residual beyond the IMU's white noise [m/s²].
        drag_gate: its gate [sigmas].
        wind_rw: the wind states' random walk [m/s/√s] (``drag="wind"``).
        drag_thrust_axis: (2,) the thrust axis's body x, y components per unit z (the
            vehicle's ``[drag] thrust_axis``), or None: the drag measurement without it.

    Returns:
        The ``InsParams``.
    """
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
        zupt_std=f(zupt_std), gate_zupt=f(zupt_gate),
        drag_body=f(np.broadcast_to(np.asarray(drag_body, float), (2,))), drag_mu_scale=f(drag_mu_scale),
        var_drag=f(drag_std**2), gate_drag=f(drag_gate), wind_rw=f(wind_rw),
        drag_thrust_axis=None if drag_thrust_axis is None else f(np.broadcast_to(np.asarray(drag_thrust_axis,
                                                                                           float), (2,))))


def check_ins_config(config) -> None:
    if not isinstance(config, InsConfig):
        raise ConfigError(f"config: expected an InsConfig, got {type(config).__name__}")
    if config.contact not in CONTACT_MODES_INS:
        raise ConfigError(f"expected one of {CONTACT_MODES_INS}, got {config.contact!r}", field="InsConfig.contact")
    if config.aid not in AID_MODES:
        raise ConfigError(f"expected one of {AID_MODES}, got {config.aid!r}", field="InsConfig.aid")
    if config.drag not in DRAG_MODES:
        raise ConfigError(f"expected one of {DRAG_MODES}, got {config.drag!r}", field="InsConfig.drag")
    for name in ("wheel", "ground", "zupt", "store_cov"):
        if not isinstance(getattr(config, name), bool):
            raise ConfigError(f"expected a bool, got {getattr(config, name)!r}", field=f"InsConfig.{name}")


def ins_imu_only(config: InsConfig) -> InsConfig:
    """The IMU-only INS of a configuration.

    Args:
        config: an INS configuration.

    Returns:
        The same configuration without collision, wheel or ground updates (the
        alignment's zero-velocity updates and the attitude aid stay: they are not
        contact).
    """
    return dataclasses.replace(config, contact="none", wheel=False, ground=False)


def make_ins_inputs(time, gyro, accel, attitude=None, collision=None, normal=None, wheel=None, rolling=None,
                    zupt=None, dtype=None, drag_mu=None) -> InsInputs:
    """``InsInputs`` from per-sample arrays with leading axes (..., T).

    numpy in, jax out; a missing field means no update (NaN attitude/wheel, False flags).

    Args:
        time: (..., T) sample times [s]; dt = 0 at the first sample.
        gyro, accel: (..., T, 3) interval-mean rate [rad/s] and specific force [m/s²].
        attitude: (..., T, 4) aid quaternion (w, x, y, z), NaN = none.
        collision: (..., T) bool.
        normal: (..., T, 3) collision normal, body frame.
        wheel: (..., T) forward speed [m/s], NaN = none.
        rolling: (..., T) bool.
        zupt: (..., T) bool: zero-velocity update.
        drag_mu: (..., T) μ of the drag measurement [1/s], NaN = none (``drag_mu_input``).
        dtype: the array dtype; default float64 when x64 is on, else float32.

    Returns:
        The ``InsInputs``.

    Raises:
        ConfigError: decreasing times or a shape that does not match ``time``.
    """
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
    drag_mu = fill(drag_mu, (), np.nan)
    for name, arr, tail in (("gyro", gyro, (3,)), ("accel", accel, (3,)), ("attitude", attitude, (4,)),
                            ("collision", collision, ()), ("normal", normal, (3,)), ("wheel", wheel, ()),
                            ("rolling", rolling, ()), ("zupt", zupt, ()), ("drag_mu", drag_mu, ())):
        if np.shape(arr) != shape + tail:
            raise ConfigError(f"{name}: expected shape {shape + tail}, got {np.shape(arr)}")
    f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    b = lambda a: jnp.asarray(a, bool)  # noqa: E731
    return InsInputs(dt=f(dt), gyro=f(gyro), accel=f(accel), attitude=f(attitude), collision=b(collision),
                     normal=f(normal), wheel=f(wheel), rolling=b(rolling), zupt=b(zupt), drag_mu=f(drag_mu))


def decimate_aid(attitude, time, rate_hz):
    """Keep the aid quaternion at ``rate_hz``, NaN elsewhere.

    Args:
        attitude: (..., T, 4) quaternions.
        time: (..., T) sample times [s].
        rate_hz: one sample per 1/rate_hz s, from the first; inf: every sample;
            None or ≤ 0: none.

    Returns:
        A copy of ``attitude`` with the dropped samples NaN.
    """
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
