"""Sensor models: IMU, wheel encoders, rotor speed / PWM readings.

Pure JAX, applied to a whole simulated batch (E, T, ...) at once, deterministic per
key.  Parameters are a NamedTuple of arrays (sweeping a noise level never
recompiles); rates are static integers (decimation factors of the base rate).

IMU sampling (``SensorConfig.sampling``): ``"integrate"`` (default) reports the mean
specific force and the mean angular rate over each sample interval (t[k-1], t[k]],
as a real IMU does behind its anti-alias filter or as delta-velocity / delta-angle
output: an impact shorter than T_s then shows its full impulse whatever its phase).
The means are formed from the recorded truth: mean acceleration (v_w[k] - v_w[k-1]) / T_s
(the simulator's velocity changes by exactly the integral of its accelerations),
rotated into the body frame at the interval's mid attitude, plus g; the mean rate is
the delta angle log(q[k-1]^-1 q[k]) / T_s.  ``"point"`` reports the value at the
sample instant (an aliasing IMU).  The first sample has no interval: its point value.
IMU (per axis): y = sat(x + b + w),  w ~ N(0, density^2 / T_s) white,
b[k+1] = b[k] + N(0, rw^2 T_s) (random walk), initial bias ~ N(0, bias0^2).
Encoder: counts = floor(theta * cpr / 2 pi + offset) as int64 (offset uniform in
[0, 1) count: the unknown phase of the code wheel), held between samples.
Rotor speed: n + N(0, sigma_n^2); PWM: the config's quadratic inverted (the PWM
that commands the true speed, quantised to 1 us).  AHRS (on by default,
``ahrs_model``): ``"mahony"`` runs a Mahony complementary filter on the simulated IMU
readings (noise, bias, saturation and all) with a magnetometer-like heading reference
(true yaw + a per-episode offset ``ahrs_heading_bias0`` + white noise
``ahrs_heading_sigma``), see ``cio_jax.sensors._ahrs``;
``"noise"`` is the true attitude rotated by a small white random rotation
(``ahrs_sigma`` rad per axis: an idealised reference with no correlated error);
``"datasheet"`` is the true attitude rotated by a first-order Gauss-Markov error per
body axis (``ahrs_tilt_sigma`` roll/pitch, ``ahrs_yaw_sigma`` yaw, correlation time
``ahrs_tau``): the spec of a commercial AHRS, by default an Xsens MTi-30 (MTi User
Manual MT0605P, section 4.3: roll/pitch dynamic 0.5 deg typical 1-sigma RMS, yaw
1.0 deg; the datasheet gives no correlation time, 2 s is our assumption).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.errors import ConfigError
from cio_jax.geometry import GRAVITY, quat_conj, quat_from_axis_angle, quat_mul, quat_to_axis_angle, quat_to_rot, yaw_from_quat
from cio_jax.sensors._ahrs import mahony_ahrs


class SensorParams(NamedTuple):
    """The sensors' noise, bias, range and AHRS parameters as JAX arrays (a pytree:
    traced, so sweeps over them do not recompile); units with each field.
    """
    accel_density: jnp.ndarray     # [m/s^2/sqrt(Hz)]
    accel_bias_rw: jnp.ndarray     # [m/s^3/sqrt(Hz)]
    accel_bias0: jnp.ndarray       # [m/s^2]
    accel_range: jnp.ndarray       # saturation [m/s^2]
    gyro_density: jnp.ndarray      # [rad/s/sqrt(Hz)]
    gyro_bias_rw: jnp.ndarray      # [rad/s^2/sqrt(Hz)]
    gyro_bias0: jnp.ndarray        # [rad/s]
    gyro_range: jnp.ndarray        # [rad/s]
    rotor_speed_sigma: jnp.ndarray  # [rev/s]
    ahrs_sigma: jnp.ndarray        # [rad] per axis (ahrs_model "noise")
    ahrs_kp: jnp.ndarray           # [1/s] Mahony tilt correction gain (ahrs_model "mahony")
    ahrs_ki: jnp.ndarray           # [1/s^2] Mahony gyro-bias integral gain
    ahrs_heading_gain: jnp.ndarray  # [1/s] heading correction gain
    ahrs_heading_sigma: jnp.ndarray  # [rad] white noise of the heading reference (magnetometer)
    ahrs_heading_bias0: jnp.ndarray  # [rad] per-episode heading-reference offset (residual hard-iron error)
    ahrs_tilt_sigma: jnp.ndarray = None  # [rad] roll/pitch error std (ahrs_model "datasheet")
    ahrs_yaw_sigma: jnp.ndarray = None   # [rad] yaw error std (ahrs_model "datasheet")
    ahrs_tau: jnp.ndarray = None         # [s] correlation time of the datasheet error

    @classmethod
    def default(cls, dtype=None):
        """A consumer MEMS IMU (ICM-20602-class): 16 g, 2000 deg/s."""
        f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
        return cls(accel_density=f(2.0e-3), accel_bias_rw=f(1.0e-4), accel_bias0=f(0.02), accel_range=f(16 * GRAVITY),
                   gyro_density=f(1.7e-4), gyro_bias_rw=f(2.0e-6), gyro_bias0=f(1.0e-3),
                   gyro_range=f(math.radians(2000.0)), rotor_speed_sigma=f(0.5), ahrs_sigma=f(math.radians(0.5)),
                   ahrs_kp=f(1.0), ahrs_ki=f(0.3), ahrs_heading_gain=f(0.2),
                   ahrs_heading_sigma=f(math.radians(2.0)), ahrs_heading_bias0=f(math.radians(1.0)),
                   ahrs_tilt_sigma=f(math.radians(0.5)), ahrs_yaw_sigma=f(math.radians(1.0)), ahrs_tau=f(2.0))

    @classmethod
    def noiseless(cls, dtype=None):
        d = cls.default(dtype)
        z = jnp.zeros_like(d.accel_density)
        return d._replace(accel_density=z, accel_bias_rw=z, accel_bias0=z, gyro_density=z, gyro_bias_rw=z,
                          gyro_bias0=z, rotor_speed_sigma=z, ahrs_sigma=z, ahrs_heading_sigma=z, ahrs_heading_bias0=z,
                          ahrs_tilt_sigma=z, ahrs_yaw_sigma=z)


SAMPLINGS = ("integrate", "point")
AHRS_MODELS = ("mahony", "noise", "datasheet")


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """Static sensor settings."""

    encoder_bits: int = 12         # counts per revolution = 2**bits
    encoder_decimation: int = 1    # encoder sampled every k base samples (held in between)
    ahrs: bool = True              # also output an attitude reference (AHRS)
    ahrs_model: str = "mahony"     # "mahony" (filter on the simulated IMU) or "noise" (truth + white noise)
    rotor: str = "speed"           # rotor readings: "speed", "pwm" or "both"
    sampling: str = "integrate"    # IMU: "integrate" (interval mean) or "point" (instantaneous)

    def check(self) -> "SensorConfig":
        if not (isinstance(self.encoder_bits, int) and 1 <= self.encoder_bits <= 30):
            raise ConfigError(f"sensors.encoder_bits: expected an integer in [1, 30], got {self.encoder_bits!r}")
        if not (isinstance(self.encoder_decimation, int) and self.encoder_decimation >= 1):
            raise ConfigError(f"sensors.encoder_decimation: expected an integer >= 1, got {self.encoder_decimation!r}")
        if not isinstance(self.ahrs, bool):
            raise ConfigError(f"sensors.ahrs: expected true or false, got {self.ahrs!r}")
        if self.ahrs_model not in AHRS_MODELS:
            raise ConfigError(f"sensors.ahrs_model: expected one of {AHRS_MODELS}, got {self.ahrs_model!r}")
        if self.sampling not in SAMPLINGS:
            raise ConfigError(f"sensors.sampling: expected one of {SAMPLINGS}, got {self.sampling!r}")
        if self.rotor not in ("speed", "pwm", "both"):
            raise ConfigError(f"sensors.rotor: expected 'speed', 'pwm' or 'both', got {self.rotor!r}")
        return self

    @property
    def counts_per_rev(self) -> int:
        return 2 ** self.encoder_bits


_SPEC_KEYS = {"encoder_bits": int, "encoder_decimation": int, "ahrs": bool, "rotor": str, "sampling": str, "ahrs_model": str}


def sensors_from_dict(d: dict, source: str = "<dict>") -> tuple[SensorConfig, SensorParams]:
    """The ``[sensors]`` table of a scenario file.

    Args:
        d: the table: any ``SensorConfig`` or ``SensorParams`` field (SI units, see the
            class docs).
        source: the file, named in errors.

    Returns:
        ``(SensorConfig, SensorParams)``: the defaults with the table's values.

    Raises:
        ConfigError: an unknown key or an invalid value (names ``sensors.KEY``).
    """
    base = SensorParams.default()
    spec_kw, par_kw = {}, {}
    for k, v in d.items():
        if k in _SPEC_KEYS:
            spec_kw[k] = v
        elif k in SensorParams._fields:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"sensors.{k}: expected a finite number >= 0, got {v!r}")
            par_kw[k] = jnp.asarray(float(v), dtype=base.accel_density.dtype)
        else:
            raise ConfigError(f"sensors.{k}: unknown key in {source}; expected one of "
                              f"{sorted(list(_SPEC_KEYS) + list(SensorParams._fields))}")
    for k in ("accel_range", "gyro_range"):
        if k in par_kw and float(par_kw[k]) <= 0:
            raise ConfigError(f"sensors.{k}: expected > 0, got {float(par_kw[k])}")
    return SensorConfig(**spec_kw).check(), base._replace(**par_kw)


def gauss_markov_error(key, shape, dt, sp: SensorParams):
    """The body-frame rotation-vector error of the "datasheet" AHRS.

    Per axis e[k] = a e[k-1] + sqrt(1 - a^2) sigma w[k], a = exp(-T_s/tau),
    stationary from the first sample (e[0] ~ N(0, sigma^2)).

    Args:
        key: PRNG key.
        shape: (E, T).
        dt: sample interval [s].
        sp: the sensor parameters (tilt and yaw sigma, tau).

    Returns:
        (E, T, 3) [rad].
    """
    sig = jnp.stack([sp.ahrs_tilt_sigma, sp.ahrs_tilt_sigma, sp.ahrs_yaw_sigma])
    w = jax.random.normal(key, tuple(shape) + (3,), sig.dtype) * sig[(None,) * len(shape)]
    a = jnp.exp(-dt / sp.ahrs_tau)
    c = jnp.sqrt(1.0 - a * a)

    def step(e, wk):
        e = a * e + c * wk
        return e, e

    _, es = jax.lax.scan(step, w[:, 0], jnp.moveaxis(w[:, 1:], 1, 0))
    return jnp.concatenate([w[:, :1], jnp.moveaxis(es, 0, 1)], axis=1)


def interval_mean_imu(dt, quat, velocity_world, accel_point, gyro_point):
    """True IMU signals averaged over each sample interval, from recorded truth.

    Rotating the world-frame mean acceleration at the mid attitude is exact to
    O((|w| T_s)^2) of the varying part.

    Args:
        dt: sample interval [s].
        quat: attitude (E, T, 4), world-from-body.
        velocity_world: velocity of the IMU point (here the CoM) (E, T, 3) [m/s].
        accel_point: instantaneous specific force (E, T, 3) (used at the first
            sample, which has no interval).
        gyro_point: instantaneous angular rate (E, T, 3).

    Returns:
        ``(specific_force, angular_rate)``, both (E, T, 3), body frame.
    """
    q0, q1 = quat[:, :-1], quat[:, 1:]
    rv = quat_to_axis_angle(quat_mul(quat_conj(q0), q1))             # body delta angle
    gyro_mean = rv / dt
    q_mid = quat_mul(q0, quat_from_axis_angle(0.5 * rv))
    dv = velocity_world[:, 1:] - velocity_world[:, :-1]
    a_w = dv / dt + jnp.broadcast_to(jnp.asarray([0.0, 0.0, GRAVITY], dv.dtype), dv.shape)
    f_mean = jnp.einsum("etji,etj->eti", quat_to_rot(q_mid), a_w)
    return (jnp.concatenate([accel_point[:, :1], f_mean], axis=1),
            jnp.concatenate([gyro_point[:, :1], gyro_mean], axis=1))


def _imu_axis(key, x, dt, density, rw, bias0, rng_limit):
    """x: (E, T, 3) -> noisy, biased, saturated."""
    k1, k2, k3 = jax.random.split(key, 3)
    E = x.shape[0]
    white = jax.random.normal(k1, x.shape, x.dtype) * (density / jnp.sqrt(dt))
    steps = jax.random.normal(k2, x.shape, x.dtype) * (rw * jnp.sqrt(dt))
    b0 = jax.random.normal(k3, (E, 1, 3), x.dtype) * bias0
    bias = b0 + jnp.cumsum(steps, axis=1)
    y = x + bias + white
    sat = jnp.any(jnp.abs(y) > rng_limit, axis=-1)
    return jnp.clip(y, -rng_limit, rng_limit), sat


class SensorOutputs(NamedTuple):
    """Sensor readings: ``accel``, ``gyro`` (E, T, 3), ``encoder_counts`` (E, T, 2)
    int, ``rotor_speed``/``rotor_pwm`` (E, T, n) or None, ``attitude`` (E, T, 4) or None,
    and ``saturated`` (E, T): whether any IMU axis was clipped.
    """
    accel: jnp.ndarray           # (E, T, 3)
    gyro: jnp.ndarray            # (E, T, 3)
    encoder_counts: jnp.ndarray  # (E, T, 2) int
    rotor_speed: jnp.ndarray     # (E, T, n) or None
    rotor_pwm: jnp.ndarray       # (E, T, n) or None
    attitude: jnp.ndarray        # (E, T, 4) or None
    saturated: jnp.ndarray       # (E, T) bool, any IMU axis clipped


def speed_to_pwm(vehicle, n):
    """The PWM that gives rotor speed n: T = a pwm^2 + b pwm + c solved for T = C_T n^2
    (the larger root).

    Args:
        vehicle: the ``VehicleParams`` (PWM map, C_T).
        n: rotor speeds [rev/s].

    Returns:
        PWM [us] (not clipped; ``apply_sensors`` clips to the PWM range).
    """
    a, b, c = vehicle.pwm_coeffs[0], vehicle.pwm_coeffs[1], vehicle.pwm_coeffs[2]
    T = vehicle.c_t * n**2
    disc = jnp.maximum(b * b - 4 * a * (c - T), 0.0)
    return (-b + jnp.sqrt(disc)) / (2 * a)


def apply_sensors(key, spec: SensorConfig, sp: SensorParams, dt, accel, gyro, wheel_angle, rotor_speed,
                  quat=None, vehicle=None, pwm_range=(1000.0, 2000.0), velocity_world=None,
                  counts_per_rev=None) -> SensorOutputs:
    """Turn true signals (E, T, ...) into sensor readings.

    Args:
        key: PRNG key.
        spec: the static sensor choices (``SensorConfig``).
        sp: the traced sensor parameters (``SensorParams``).
        dt: sample interval [s].
        accel: instantaneous specific force at the samples (E, T, 3).
        gyro: instantaneous angular rate (E, T, 3).
        wheel_angle: wheel angles (E, T, 2) [rad].
        rotor_speed: rotor speeds (E, T, n) [rev/s].
        quat: true attitude (E, T, 4): needed with ``spec.sampling == "integrate"``
            and with ``spec.ahrs``.
        vehicle: ``VehicleParams``, for PWM readings.
        pwm_range: (min, max) PWM [us].
        velocity_world: (E, T, 3), needed with ``spec.sampling == "integrate"``
            (``interval_mean_imu``).
        counts_per_rev: an array (traced) replacing ``spec.counts_per_rev`` (sweeps
            over encoder resolution without recompiling).

    Returns:
        The ``SensorOutputs``.

    Raises:
        ConfigError: a reading that needs an input not given (names ``sensors.KEY``).
    """
    ka, kg, ke, kn, kq = jax.random.split(key, 5)
    if spec.sampling == "integrate":
        if quat is None or velocity_world is None:
            raise ConfigError("sensors.sampling: 'integrate' needs the true attitude and world velocity "
                              "(use sampling = 'point' without them)")
        accel, gyro = interval_mean_imu(dt, quat, velocity_world, accel, gyro)
    a, sat_a = _imu_axis(ka, accel, dt, sp.accel_density, sp.accel_bias_rw, sp.accel_bias0, sp.accel_range)
    g, sat_g = _imu_axis(kg, gyro, dt, sp.gyro_density, sp.gyro_bias_rw, sp.gyro_bias0, sp.gyro_range)
    cpr = spec.counts_per_rev if counts_per_rev is None else counts_per_rev
    offset = jax.random.uniform(ke, (wheel_angle.shape[0], 1, 2), wheel_angle.dtype)
    counts = jnp.floor(wheel_angle * (cpr / (2 * jnp.pi)) + offset).astype(jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)
    if spec.encoder_decimation > 1:
        T = counts.shape[1]
        idx = (jnp.arange(T) // spec.encoder_decimation) * spec.encoder_decimation
        counts = counts[:, idx]
    n = jnp.maximum(rotor_speed + jax.random.normal(kn, rotor_speed.shape, rotor_speed.dtype) * sp.rotor_speed_sigma, 0.0)
    pwm = None
    if spec.rotor in ("pwm", "both"):
        if vehicle is None:
            raise ConfigError("sensors.rotor: PWM readings need the vehicle's PWM map")
        pwm = jnp.clip(jnp.round(speed_to_pwm(vehicle, rotor_speed)), pwm_range[0], pwm_range[1])
    att = None
    if spec.ahrs:
        if quat is None:
            raise ConfigError("sensors.ahrs: an AHRS output needs the true attitude")
        if spec.ahrs_model == "noise":
            rv = jax.random.normal(kq, quat.shape[:-1] + (3,), quat.dtype) * sp.ahrs_sigma
            dq = jnp.concatenate([jnp.ones(quat.shape[:-1] + (1,), quat.dtype), 0.5 * rv], axis=-1)
            dq = dq / jnp.linalg.norm(dq, axis=-1, keepdims=True)
            att = quat_mul(quat, dq)
        elif spec.ahrs_model == "datasheet":
            att = quat_mul(quat, quat_from_axis_angle(gauss_markov_error(kq, quat.shape[:-1], dt, sp)))
        else:
            kq, kb = jax.random.split(kq)
            yaw_ref = (yaw_from_quat(quat) + jax.random.normal(kq, quat.shape[:-1], quat.dtype) * sp.ahrs_heading_sigma
                       + jax.random.normal(kb, quat.shape[:1] + (1,), quat.dtype) * sp.ahrs_heading_bias0)
            att = mahony_ahrs(a, g, dt, quat[:, 0], yaw_ref, sp.ahrs_kp, sp.ahrs_ki, sp.ahrs_heading_gain)
        att = att * jnp.sign(att[..., :1] + 1e-30)
    return SensorOutputs(a, g, counts, n if spec.rotor in ("speed", "both") else None, pwm, att, sat_a | sat_g)
