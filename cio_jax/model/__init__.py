"""Vehicle model: configuration, thrust and mixer, multibody dynamics, MJCF."""

from cio_jax.model._validate import PhysicsWarning, read_text, thrust_to_weight
from cio_jax.model._keys import THRUST_AXIS_MAX
from cio_jax.model.config import BUILTIN, PwmMap, VehicleConfig, default, load, loads
from cio_jax.model._derived import derived
from cio_jax.model.dynamics import (
    Accelerations,
    WheelContactWrench,
    accelerations,
    gyroscopic_wheel_term,
    rolling_kinematics,
    wheel_centres,
    wheel_contact_wrench,
)
from cio_jax.model.params import VehicleParams, angular_momentum, system_inertia
from cio_jax.model.drag import (aero_force, body_drag, drag_mu, drag_specific_force, hover_mu, rotor_drag,
                                rotor_drag_moment)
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

__all__ = [
    # configuration
    "BUILTIN", "PwmMap", "VehicleConfig", "default", "load", "loads", "derived",
    "PhysicsWarning", "read_text", "thrust_to_weight", "THRUST_AXIS_MAX",
    # parameters, rotors and mixer
    "VehicleParams", "angular_momentum", "system_inertia",
    "GRAVITY", "Allocation", "allocate", "drag_torque", "hover_speed", "input_wrench", "mixer4", "mixer_matrix",
    "pwm_to_speed", "pwm_to_thrust", "thrust",
    # aerodynamic drag
    "aero_force", "body_drag", "drag_mu", "drag_specific_force", "hover_mu", "rotor_drag", "rotor_drag_moment",
    # multibody dynamics
    "Accelerations", "WheelContactWrench", "accelerations", "gyroscopic_wheel_term", "rolling_kinematics",
    "wheel_centres", "wheel_contact_wrench",
]

from cio_jax.model.mjcf import (CONTACT_SENSORS, N_SEGMENTS, TYRE_RADIUS, WHEEL_NAMES, Box, ContactProps, Plane,
                                load_model, tyre_polygon_radius)

__all__ += ["CONTACT_SENSORS", "N_SEGMENTS", "TYRE_RADIUS", "WHEEL_NAMES", "Box", "ContactProps", "Plane",
            "load_model", "tyre_polygon_radius"]
