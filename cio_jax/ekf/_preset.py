"""The evaluation preset of the robot_localization family with its process noise
from measurement (``measured_params``).  docs/ekf.md, "The measured preset".

In robot_localization's model the angular rate ω and the linear acceleration a
are random-walk states: x_{k+1} = x_k + w_k with Cov(w_k) = Q dt.  Their rate Q is
what the vehicle's angular acceleration and jerk put into one sample, and it can
be read off the IMU itself: the gyro measures y_k = ω_k + b + n_k with white n_k of
variance σ² = density²/dt (the interval-mean IMU), so the increment
Δy_k = y_{k+1} − y_k = Δω_k + n_{k+1} − n_k has

    E[Δy²] = Q dt + 2 σ²     ⇒     Q = (mean(Δy²) − 2 density²/dt) / dt,

per axis, pooled over every episode and sample of the log (non-finite samples
left out; the bias drops out of the difference).  The same with the accelerometer
gives Q on the acceleration states (its increments include the collisions'
spikes: the filter is a linear minimum-mean-square estimator, so the second
moment, spikes included, is the honest figure; a robust spread would call a
collision impossible).  A log whose increments are all noise gets the floor
``Q_FLOOR_FRACTION`` × 2σ²/dt.  Nothing is added to position, attitude or
velocity: they integrate the rate and acceleration states, whose uncertainty
reaches them through the transition (F P Fᵀ).  The measurement noise is the
IMU's datasheet density (R = density²/dt) and the bias states random-walk at the
datasheet's bias instability, from ``cio_jax.sensors.SensorParams``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.sensors import SensorParams
from cio_jax.ekf._config import bias_Q, default_params
from cio_jax.ekf._model import N_STATE

#: a log's measured Q never goes below this fraction of its noise increment rate 2σ²/dt
Q_FLOOR_FRACTION = 0.01
#: the AHRS as an aid of the measured preset: fused at this rate with these σ
#: (measured on held-out table2/table3 seeds, docs/ekf.md)
AHRS_AID_RATE_HZ = 1.0
AHRS_AID_TILT_STD = 0.03
AHRS_AID_YAW_STD = 0.05


class MeasuredQ(NamedTuple):
    """What ``measured_q`` found (per body axis)."""

    q_rate: np.ndarray     # (3,) (rad/s)²/s on the rate states
    q_accel: np.ndarray    # (3,) (m/s²)²/s on the acceleration states
    gyro_var: float        # σ² = density²/dt of one gyro sample, (rad/s)²
    accel_var: float       # σ² of one accelerometer sample, (m/s²)²
    dt: float              # s
    n_increments: int


def _sensor(sensor_params):
    return sensor_params if sensor_params is not None else SensorParams.default()


def measured_q(time, gyro, accel, sensor_params=None) -> MeasuredQ:
    """Q on the rate and acceleration states from the IMU's own increments (module doc).

    Args:
        time: (E, T) or (T,) sample times [s].
        gyro, accel: (..., T, 3) IMU samples.
        sensor_params: the IMU's ``SensorParams`` (white-noise densities); default
            the simulator's default IMU.

    Returns:
        The ``MeasuredQ``.

    Raises:
        ConfigError: shapes that do not match, fewer than 3 samples, no finite pair.
    """
    t = np.asarray(time, float)
    g = np.asarray(gyro, float)
    a = np.asarray(accel, float)
    if g.ndim == 2:
        t, g, a = t[None], g[None], a[None]
    if g.shape[-1] != 3 or a.shape != g.shape or t.shape != g.shape[:-1]:
        raise ConfigError(f"measured_q: expected time (E, T), gyro and accel (E, T, 3), got {t.shape}, {g.shape}, "
                          f"{a.shape}")
    if t.shape[-1] < 3:
        raise ConfigError(f"measured_q: time: expected at least 3 samples per episode, got {t.shape[-1]}")
    d = np.diff(t, axis=-1)
    dt = float(np.median(d[np.isfinite(d)]))
    if not dt > 0:
        raise ConfigError(f"measured_q: time: expected increasing sample times, median step {dt!r}")
    sp = _sensor(sensor_params)
    var_g = float(sp.gyro_density) ** 2 / dt
    var_a = float(sp.accel_density) ** 2 / dt

    def rate(x, var):
        dx = np.diff(x, axis=-2).reshape(-1, 3)
        dx = dx[np.all(np.isfinite(dx), axis=-1)]
        if dx.shape[0] == 0:
            raise ConfigError("measured_q: no finite pair of consecutive IMU samples")
        ms = np.mean(dx**2, axis=0)
        return np.maximum(ms - 2 * var, Q_FLOOR_FRACTION * 2 * var) / dt, dx.shape[0]

    qr, n = rate(g, var_g)
    qa, _ = rate(a, var_a)
    return MeasuredQ(qr, qa, var_g, var_a, dt, int(n))


def measured_params(time, gyro, accel, dtype=jnp.float64, *, sensor_params=None, attitude_tilt_std=AHRS_AID_TILT_STD,
                    attitude_yaw_std=AHRS_AID_YAW_STD, **kw):
    """21-state ``EkfParams`` of the measured preset.

    Q on the rate and acceleration states from ``measured_q``, zero on position,
    attitude and velocity, the bias random walks and R from the IMU's datasheet,
    the AHRS aid's σ (roll, pitch, yaw) in R_attitude.

    Args:
        time, gyro, accel: as ``measured_q``.
        dtype: the array dtype.
        sensor_params: the IMU's ``SensorParams``; default the simulator's default IMU.
        attitude_tilt_std, attitude_yaw_std: σ of the AHRS aid [rad].
        **kw: other ``default_params`` keywords (σ_n, gates, limits, ...).

    Returns:
        The ``EkfParams`` (for ``EkfConfig(bias=True)``).
    """
    mq = measured_q(time, gyro, accel, sensor_params)
    sp = _sensor(sensor_params)
    diag = np.zeros(N_STATE)
    diag[9:12] = mq.q_rate
    diag[12:15] = mq.q_accel
    Q = bias_Q(jnp.diag(jnp.asarray(diag, dtype)), dtype, float(sp.accel_bias_rw), float(sp.gyro_bias_rw))
    p = default_params(dtype, Q=Q, bias=True, gyro_std=float(np.sqrt(mq.gyro_var)),
                       accel_std=float(np.sqrt(mq.accel_var)), **kw)
    return p._replace(R_attitude=jnp.diag(jnp.asarray([attitude_tilt_std**2, attitude_tilt_std**2,
                                                       attitude_yaw_std**2], dtype)))
