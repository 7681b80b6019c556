"""The flight-log schema ``cio_jax.flightlog`` version 1: the field table, the one
source of truth for the reader, the writer, ``validate`` and docs/schema.md.

One schema for logged and simulated flights.  Episodes are stacked on a leading
axis E, time on axis T (all episodes of one file share T).  Required fields:
``/time``, ``/imu/accel``, ``/imu/gyro``, ``/mode``.  Everything else is optional
(an IMU-only log is valid for the EKF).
"""

from __future__ import annotations

import dataclasses

import numpy as np

SCHEMA_NAME = "cio_jax.flightlog"
SCHEMA_VERSION = 1

# Tolerance on |q| - 1 for quaternions and on |normal| in {0, 1}.
UNIT_NORM_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class Field:
    """One dataset of the schema.

    ``shape`` uses the symbols "E" (episodes), "T" (time steps), "R" (rotors) and
    integers for fixed sizes.  ``attr`` is the attribute name on ``FlightLog``
    (or ``Truth`` for paths under /truth/).
    """

    path: str
    attr: str
    shape: tuple
    dtype: np.dtype
    units: str
    frame: str
    required: bool
    doc: str

    @property
    def group(self) -> str:
        return self.path.rsplit("/", 1)[0] or "/"

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[1]


F64, I64, I8, B = np.dtype("float64"), np.dtype("int64"), np.dtype("int8"), np.dtype("bool")

# The schema, in file order.  Single source of truth for reader, writer, validate and docs.
FIELDS: tuple[Field, ...] = (
    Field("/time", "time", ("E", "T"), F64, "s", "none", True,
          "sample time, strictly increasing within each episode"),
    Field("/imu/accel", "accel", ("E", "T", 3), F64, "m/s^2", "body", True,
          "specific force (gravity not included: +9.81 on z at hover)"),
    Field("/imu/gyro", "gyro", ("E", "T", 3), F64, "rad/s", "body", True,
          "angular velocity of the body"),
    Field("/imu/attitude", "attitude", ("E", "T", 4), F64, "1", "world-from-body", False,
          "AHRS unit quaternion (w, x, y, z)"),
    Field("/encoder/counts", "encoder_counts", ("E", "T", 2), I64, "count", "wheel [left, right]", False,
          "wheel encoder counts relative to the body; attribute counts_per_rev (int > 0)"),
    Field("/rotor/speed", "rotor_speed", ("E", "T", "R"), F64, "rev/s", "rotor index", False,
          "rotor speeds n_i"),
    Field("/rotor/pwm", "rotor_pwm", ("E", "T", "R"), F64, "us", "rotor index", False,
          "motor PWM commands"),
    Field("/mode", "mode", ("E", "T"), I8, "1", "none", True,
          "0 = flying, 1 = rolling (a vehicle without wheels: on the ground)"),
    # Validity masks of optional streams that do not cover the whole log (an importer
    # keeps the IMU's span; a stream that starts late or ends early is NaN-filled, or
    # held for integer fields, outside its span and marked False here).  Absent = all valid.
    Field("/valid/attitude", "attitude_valid", ("E", "T"), B, "1", "none", False,
          "True where /imu/attitude holds data (NaN elsewhere)"),
    Field("/valid/rotor", "rotor_valid", ("E", "T"), B, "1", "none", False,
          "True where /rotor/speed and /rotor/pwm hold data (NaN elsewhere)"),
    Field("/valid/encoder", "encoder_valid", ("E", "T"), B, "1", "none", False,
          "True where /encoder/counts holds data (held values elsewhere)"),
    Field("/valid/mode", "mode_valid", ("E", "T"), B, "1", "none", False,
          "True where /mode comes from the source (0 elsewhere)"),
)

# data field -> its validity mask attribute (NaN allowed where the mask is False)
MASKED = {"attitude": "attitude_valid", "rotor_speed": "rotor_valid", "rotor_pwm": "rotor_valid"}

TRUTH_FIELDS: tuple[Field, ...] = (
    Field("/truth/position", "position", ("E", "T", 3), F64, "m", "world", False,
          "CoM position"),
    Field("/truth/velocity", "velocity", ("E", "T", 3), F64, "m/s", "body", False,
          "CoM velocity"),
    Field("/truth/quat", "quat", ("E", "T", 4), F64, "1", "world-from-body", False,
          "attitude, unit quaternion (w, x, y, z)"),
    Field("/truth/angular_velocity", "angular_velocity", ("E", "T", 3), F64, "rad/s", "body", False,
          "body angular velocity"),
    Field("/truth/wheel_angle", "wheel_angle", ("E", "T", 2), F64, "rad", "wheel [left, right]", False,
          "wheel angle relative to the body"),
    Field("/truth/wheel_rate", "wheel_rate", ("E", "T", 2), F64, "rad/s", "wheel [left, right]", False,
          "wheel rate relative to the body"),
    Field("/truth/contact_force", "contact_force", ("E", "T", 3), F64, "N", "body", False,
          "total external contact force on the vehicle"),
    Field("/truth/contact_force_mean", "contact_force_mean", ("E", "T", 3), F64, "N", "body", False,
          "contact force averaged over the sample interval (t[k-1], t[k]] (from momentum; "
          "what an integrating IMU sees)"),
    Field("/truth/contact_moment", "contact_moment", ("E", "T", 3), F64, "N m", "body, about the CoM", False,
          "total external contact moment about the CoM"),
    Field("/truth/wheel_contact_force", "wheel_contact_force", ("E", "T", 2, 3), F64, "N",
          "body; wheel [left, right]", False, "contact force on each wheel"),
    Field("/truth/wheel_contact_point", "wheel_contact_point", ("E", "T", 2, 3), F64, "m",
          "body, from the CoM; wheel [left, right]", False, "contact point on each wheel"),
    Field("/truth/in_collision", "in_collision", ("E", "T"), B, "1", "none", False,
          "contact with anything but the floor in flight, or with a wall/obstacle while rolling"),
    Field("/truth/normal", "normal", ("E", "T", 3), F64, "1", "body", False,
          "collision normal, unit vector (zero when not in collision)"),
    Field("/truth/floor_contact", "floor_contact", ("E", "T"), B, "1", "none", False,
          "touching the floor"),
    Field("/truth/aero_force", "aero_force", ("E", "T", 3), F64, "N", "body", False,
          "aerodynamic drag force on the vehicle (rotor and body drag; absent when not simulated)"),
)

# A reference trajectory that is not ground truth: motion capture, the flight stack's
# own (GPS-aided) state estimate, or the GPS receiver's own (Doppler) velocity.  The group carries the string attributes ``source``
# (REFERENCE_SOURCES) and ``label`` (where it came from, e.g. "PX4 vehicle_local_position").
# NaN is allowed where the field's mask (``*_valid``) is False: no reference there
# (outside the stream's span, or a sample the source marks invalid).
REFERENCE_FIELDS: tuple[Field, ...] = (
    Field("/reference/position", "position", ("E", "T", 3), F64, "m", "world", False,
          "reference position (motion capture, or the flight stack's estimate)"),
    Field("/reference/velocity", "velocity", ("E", "T", 3), F64, "m/s", "world", False,
          "reference velocity in the world frame"),
    Field("/reference/velocity_body", "velocity_body", ("E", "T", 3), F64, "m/s", "body", False,
          "reference velocity in the body frame"),
    Field("/reference/quat", "quat", ("E", "T", 4), F64, "1", "world-from-body", False,
          "reference attitude, unit quaternion (w, x, y, z)"),
    Field("/reference/position_valid", "position_valid", ("E", "T", 3), B, "1", "none", False,
          "True where the component of /reference/position holds data (NaN elsewhere)"),
    Field("/reference/velocity_valid", "velocity_valid", ("E", "T", 3), B, "1", "none", False,
          "True where the component of /reference/velocity (or velocity_body) holds data (NaN elsewhere)"),
    Field("/reference/quat_valid", "quat_valid", ("E", "T"), B, "1", "none", False,
          "True where /reference/quat holds data (NaN elsewhere)"),
)
REFERENCE_SOURCES = ("mocap", "estimate", "gps")
REFERENCE_SOURCE_NAMES = {"mocap": "motion capture", "estimate": "estimate", "gps": "GPS receiver"}
# reference data field -> its mask
REFERENCE_MASKED = {"position": "position_valid", "velocity": "velocity_valid", "velocity_body": "velocity_valid",
                    "quat": "quat_valid"}

ALL_FIELDS = FIELDS + TRUTH_FIELDS + REFERENCE_FIELDS
BY_PATH = {f.path: f for f in ALL_FIELDS}
GROUPS = ("/imu", "/encoder", "/rotor", "/valid", "/truth", "/reference")
# A user-extension group: the reader ignores whatever is under it.
EXTRA_GROUP = "/extra"
ROOT_ATTRS = ("schema", "schema_version", "vehicle_toml", "generator_json", "source")
QUAT_PATHS = ("/imu/attitude", "/truth/quat")
