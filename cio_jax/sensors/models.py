"""Sensor models: IMU, wheel encoders, rotor speed / PWM readings.

Pure JAX, applied to a whole simulated batch (E, T, ...) at once, deterministic per
key.  Parameters are a NamedTuple of arrays (sweeping a noise level never
recompiles); rates are static integers (decimation factors of the base rate).

IMU (per axis): y = sat(x + b + w),  w ~ N(0, density^2 / T_s) white,
b[k+1] = b[k] + N(0, rw^2 T_s) (random walk), initial bias ~ N(0, bias0^2).
Encoder: counts = floor(theta * cpr / 2 pi + offset) as int64 (offset uniform in
[0, 1) count: the unknown phase of the code wheel), held between samples.
Rotor speed: n + N(0, sigma_n^2); PWM: the config's quadratic inverted.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.errors import ConfigError


class SensorParams(NamedTuple):
    accel_density: jnp.ndarray     # [m/s^2/sqrt(Hz)]
    accel_bias_rw: jnp.ndarray     # [m/s^3/sqrt(Hz)]
    accel_bias0: jnp.ndarray       # [m/s^2]
    accel_range: jnp.ndarray       # saturation [m/s^2]
    gyro_density: jnp.ndarray      # [rad/s/sqrt(Hz)]
    gyro_bias_rw: jnp.ndarray      # [rad/s^2/sqrt(Hz)]
    gyro_bias0: jnp.ndarray        # [rad/s]
    gyro_range: jnp.ndarray        # [rad/s]
    rotor_speed_sigma: jnp.ndarray  # [rev/s]

    @classmethod
    def default(cls, dtype=None):
        """A consumer MEMS IMU (ICM-20602-class): 16 g, 2000 deg/s."""
        f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
        return cls(accel_density=f(2.0e-3), accel_bias_rw=f(1.0e-4), accel_bias0=f(0.02), accel_range=f(16 * 9.81),
                   gyro_density=f(1.7e-4), gyro_bias_rw=f(2.0e-6), gyro_bias0=f(1.0e-3),
                   gyro_range=f(math.radians(2000.0)), rotor_speed_sigma=f(0.5))

    @classmethod
    def noiseless(cls, dtype=None):
        d = cls.default(dtype)
        z = jnp.zeros_like(d.accel_density)
        return d._replace(accel_density=z, accel_bias_rw=z, accel_bias0=z, gyro_density=z, gyro_bias_rw=z,
                          gyro_bias0=z, rotor_speed_sigma=z)


class SensorSpec(NamedTuple):
    """Static sensor settings."""

    encoder_bits: int = 12         # counts per revolution = 2**bits
    encoder_decimation: int = 1    # encoder sampled every k base samples (held in between)
    ahrs: bool = False             # also output an attitude (truth + small noise)

    def check(self) -> "SensorSpec":
        if not (isinstance(self.encoder_bits, int) and 1 <= self.encoder_bits <= 30):
            raise ConfigError(f"sensors.encoder_bits: expected an integer in [1, 30], got {self.encoder_bits!r}")
        if not (isinstance(self.encoder_decimation, int) and self.encoder_decimation >= 1):
            raise ConfigError(f"sensors.encoder_decimation: expected an integer >= 1, got {self.encoder_decimation!r}")
        return self

    @property
    def counts_per_rev(self) -> int:
        return 2 ** self.encoder_bits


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
    accel: jnp.ndarray           # (E, T, 3)
    gyro: jnp.ndarray            # (E, T, 3)
    encoder_counts: jnp.ndarray  # (E, T, 2) int
    rotor_speed: jnp.ndarray     # (E, T, n)
    saturated: jnp.ndarray       # (E, T) bool, any IMU axis clipped


def apply_sensors(key, spec: SensorSpec, sp: SensorParams, dt, accel, gyro, wheel_angle, rotor_speed) -> SensorOutputs:
    """Turn true signals (E, T, ...) into sensor readings."""
    ka, kg, ke, kn = jax.random.split(key, 4)
    a, sat_a = _imu_axis(ka, accel, dt, sp.accel_density, sp.accel_bias_rw, sp.accel_bias0, sp.accel_range)
    g, sat_g = _imu_axis(kg, gyro, dt, sp.gyro_density, sp.gyro_bias_rw, sp.gyro_bias0, sp.gyro_range)
    cpr = spec.counts_per_rev
    offset = jax.random.uniform(ke, (wheel_angle.shape[0], 1, 2), wheel_angle.dtype)
    counts = jnp.floor(wheel_angle * (cpr / (2 * jnp.pi)) + offset).astype(jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)
    if spec.encoder_decimation > 1:
        T = counts.shape[1]
        idx = (jnp.arange(T) // spec.encoder_decimation) * spec.encoder_decimation
        counts = counts[:, idx]
    n = rotor_speed + jax.random.normal(kn, rotor_speed.shape, rotor_speed.dtype) * sp.rotor_speed_sigma
    return SensorOutputs(a, g, counts, jnp.maximum(n, 0.0), sat_a | sat_g)
