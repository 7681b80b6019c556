"""Vehicle model: configuration, thrust and mixer, multibody dynamics, MJCF."""

from cio_jax.model.config import ConfigError, PwmMap, VehicleConfig, default, load, loads
from cio_jax.model.dynamics import (
    Accelerations,
    WheelContactWrench,
    accelerations,
    gyroscopic_wheel_term,
    quat_to_rot,
    rolling_kinematics,
    wheel_centres,
    wheel_contact_wrench,
)
from cio_jax.model.params import VehicleParams, angular_momentum, system_inertia
from cio_jax.model.rotors import (
    GRAVITY,
    Allocation,
    allocate,
    drag_torque,
    hover_speed,
    input_wrench,
    mixer4,
    mixer_matrix,
    pwm_to_speed,
    pwm_to_thrust,
    thrust,
)
from cio_jax.model._validate import PhysicsWarning, read_text, thrust_to_weight
