"""Sensor models (IMU, encoders, rotor speed / PWM, AHRS); see docs/simulation.md."""

from cio_jax.sensors._ahrs import mahony_ahrs, mahony_step
from cio_jax.sensors.models import SensorOutputs, SensorParams, SensorConfig, apply_sensors, interval_mean_imu, sensors_from_dict, speed_to_pwm

__all__ = ["SensorOutputs", "SensorParams", "SensorConfig", "apply_sensors", "interval_mean_imu", "mahony_ahrs",
           "mahony_step", "sensors_from_dict", "speed_to_pwm"]
