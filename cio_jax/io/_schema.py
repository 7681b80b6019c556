"""The flight-log schema ``cio_jax.flightlog`` version 1: field table, in-memory
containers and validation.  See docs/schema.md for the human-readable table.

One schema for logged and simulated flights.  Episodes are stacked on a leading
axis E, time on axis T (all episodes of one file share T).  Required fields:
``/time``, ``/imu/accel``, ``/imu/gyro``, ``/mode``.  Everything else is optional
(an IMU-only log is valid for the EKF); consumers that need a field call
``require(log, ...)``, which fails with a message naming what is missing.

Containers: ``FlightLog`` and ``Truth`` are frozen dataclasses of numpy arrays
(host data, not pytrees: they carry strings and optional fields, and must not cross
``jax.jit``; estimators take the arrays they need).  Validation never fixes
anything: wrong dtype, shape, unit, non-increasing time or a NaN/Inf is a
``SchemaError`` that names the HDF5 path of the field.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Iterable, Sequence

import numpy as np

from cio_jax.errors import ConfigError, SchemaError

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


# --------------------------------------------------------------------------- containers

def _take(x, idx):
    return None if x is None else x[idx]


@dataclasses.dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth (simulation, motion capture).  Every field optional, (E, T, ...)."""

    position: np.ndarray | None = None
    velocity: np.ndarray | None = None
    quat: np.ndarray | None = None
    angular_velocity: np.ndarray | None = None
    wheel_angle: np.ndarray | None = None
    wheel_rate: np.ndarray | None = None
    contact_force: np.ndarray | None = None
    contact_force_mean: np.ndarray | None = None
    contact_moment: np.ndarray | None = None
    wheel_contact_force: np.ndarray | None = None
    wheel_contact_point: np.ndarray | None = None
    in_collision: np.ndarray | None = None
    normal: np.ndarray | None = None
    floor_contact: np.ndarray | None = None

    def episodes(self, idx) -> "Truth":
        idx = _episode_index(idx)
        return Truth(**{f.attr: _take(getattr(self, f.attr), idx) for f in TRUTH_FIELDS})

    def present(self) -> tuple[str, ...]:
        return tuple(f.attr for f in TRUTH_FIELDS if getattr(self, f.attr) is not None)


@dataclasses.dataclass(frozen=True, eq=False)
class Reference:
    """A reference trajectory that is not ground truth (docs/schema.md, "/reference"):
    ``source`` "mocap" (motion capture) or "estimate" (the flight stack's own,
    e.g. GPS-aided, state estimate), ``label`` where it came from.  Arrays (E, T, ...),
    each optional; NaN only where the field's mask is False."""

    source: str
    label: str = ""
    position: np.ndarray | None = None
    velocity: np.ndarray | None = None
    velocity_body: np.ndarray | None = None
    quat: np.ndarray | None = None
    position_valid: np.ndarray | None = None
    velocity_valid: np.ndarray | None = None
    quat_valid: np.ndarray | None = None

    def episodes(self, idx) -> "Reference":
        idx = _episode_index(idx)
        return dataclasses.replace(self, **{f.attr: _take(getattr(self, f.attr), idx) for f in REFERENCE_FIELDS})

    def map_arrays(self, fn) -> "Reference":
        return dataclasses.replace(self, **{f.attr: None if getattr(self, f.attr) is None else fn(getattr(self, f.attr))
                                            for f in REFERENCE_FIELDS})

    def present(self) -> tuple[str, ...]:
        return tuple(f.attr for f in REFERENCE_FIELDS if getattr(self, f.attr) is not None)

    def describe(self) -> str:
        """The source as printed: 'estimate (PX4 vehicle_local_position)', 'motion capture (vicon)'."""
        name = REFERENCE_SOURCE_NAMES.get(self.source, self.source)
        return f"{name} ({self.label})" if self.label else name

    def data(self, attr: str):
        """A reference field as float data, NaN where its mask is False (None if absent)."""
        x = getattr(self, attr)
        if x is None:
            return None
        x = np.asarray(x, np.float64)
        m = getattr(self, REFERENCE_MASKED[attr])
        if m is None:
            return x
        m = np.asarray(m, bool)
        return np.where(m if m.ndim == x.ndim else m[..., None], x, np.nan)


@dataclasses.dataclass(frozen=True, eq=False)
class FlightLog:
    """A batch of E episodes of T samples (numpy arrays; see docs/schema.md).

    ``vehicle_toml`` is the vehicle config text (``cio_jax.model.loads`` reads it);
    the empty string means "vehicle unknown" (e.g. a PX4 log imported without a
    vehicle file).  ``generator_json`` is JSON text describing what produced the
    log (scenario and sensor settings, or the import mapping).
    ``log[i]``/``log[a:b]``/``log[[...]]`` select episodes (the axis is kept).
    """

    time: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    mode: np.ndarray
    attitude: np.ndarray | None = None
    encoder_counts: np.ndarray | None = None
    counts_per_rev: int | None = None
    rotor_speed: np.ndarray | None = None
    rotor_pwm: np.ndarray | None = None
    attitude_valid: np.ndarray | None = None
    rotor_valid: np.ndarray | None = None
    encoder_valid: np.ndarray | None = None
    mode_valid: np.ndarray | None = None
    truth: Truth | None = None
    reference: Reference | None = None
    vehicle_toml: str = ""
    generator_json: str = "{}"
    source: str = "sim"

    # -- sizes ---------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return int(np.shape(self.time)[0])

    @property
    def n_steps(self) -> int:
        return int(np.shape(self.time)[1])

    @property
    def n_rotors(self) -> int | None:
        for x in (self.rotor_speed, self.rotor_pwm):
            if x is not None:
                return int(np.shape(x)[-1])
        return None

    def __len__(self) -> int:
        return self.n_episodes

    # -- episode selection -----------------------------------------------------
    def episodes(self, idx) -> "FlightLog":
        """Episodes ``idx`` (int, slice, or sequence of ints); the E axis is kept."""
        idx = _episode_index(idx)
        kw = {f.attr: _take(getattr(self, f.attr), idx) for f in FIELDS}
        return dataclasses.replace(
            self, **kw, truth=None if self.truth is None else self.truth.episodes(idx),
            reference=None if self.reference is None else self.reference.episodes(idx))

    __getitem__ = episodes

    def windows(self, n_steps: int) -> "FlightLog":
        """Every episode cut into consecutive windows of ``n_steps`` samples, each an
        episode of its own: (E, T, ...) -> (E * (T // n_steps), n_steps, ...), episode
        by episode, the last ``T % n_steps`` samples of each dropped.  For tuning and
        evaluating on one long flight (`cio tune --window`): a validation split needs
        more than one episode.  Times stay those of the source."""
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 2:
            raise SchemaError(f"windows: n_steps: expected an integer >= 2, got {n_steps!r}")
        T = self.n_steps
        W = T // int(n_steps)
        if W < 1:
            raise SchemaError(f"windows: a window of {n_steps} samples is longer than the log ({T} samples)")
        cut = lambda x: None if x is None else np.ascontiguousarray(  # noqa: E731
            np.asarray(x)[:, :W * n_steps].reshape((x.shape[0] * W, int(n_steps)) + x.shape[2:]))
        kw = {f.attr: cut(getattr(self, f.attr)) for f in FIELDS}
        truth = None if self.truth is None else Truth(**{f.attr: cut(getattr(self.truth, f.attr)) for f in TRUTH_FIELDS})
        ref = None if self.reference is None else self.reference.map_arrays(cut)
        return dataclasses.replace(self, **kw, truth=truth, reference=ref)

    def replace(self, **changes) -> "FlightLog":
        return dataclasses.replace(self, **changes)

    def valid_data(self, attr: str):
        """A masked stream (``attitude``, ``rotor_speed``, ``rotor_pwm``) as float data
        with NaN wherever its ``/valid`` mask is False (the estimators skip non-finite
        samples), or None when the log has no such stream.  Consumers call this rather
        than reading the raw field, so a sample outside a late or early-ending topic's
        span never reaches a filter, whatever value the importer left there."""
        if attr not in MASKED:
            raise SchemaError(f"valid_data: expected one of {', '.join(MASKED)}, got {attr!r}")
        x = getattr(self, attr)
        if x is None:
            return None
        m = getattr(self, MASKED[attr])
        x = np.asarray(x, dtype=np.float64)
        if m is None:
            return x
        m = np.asarray(m, bool)
        return np.where(m.reshape(m.shape + (1,) * (x.ndim - 2)), x, np.nan)

    def vehicle(self):
        """The vehicle config stored with the log (``SchemaError`` if none)."""
        require(self, "vehicle")
        from cio_jax.model import loads

        return loads(self.vehicle_toml, source="log vehicle_toml")

    def generator(self) -> Any:
        return json.loads(self.generator_json)


def _episode_index(idx):
    if isinstance(idx, (int, np.integer)):
        return slice(int(idx), int(idx) + 1) if idx != -1 else slice(-1, None)
    if isinstance(idx, slice):
        return idx
    arr = np.asarray(idx)
    if arr.dtype == bool or np.issubdtype(arr.dtype, np.integer):
        return arr
    raise SchemaError(f"episodes: expected an int, a slice or a sequence of ints, got {idx!r}")


# --------------------------------------------------------------------------- validation

def _shape_sym(shape: tuple, sizes: dict) -> tuple[str, tuple]:
    sym = "(" + ", ".join("n_rotors" if s == "R" else str(s) for s in shape) + ")"
    return sym, tuple(sizes.get(s, s) if isinstance(s, str) else s for s in shape)


def check_array(f: Field, x: Any, sizes: dict, valid: np.ndarray | None = None) -> None:
    """Check one field's type, dtype, shape and finiteness; ``sizes`` maps E, T, R.
    ``valid`` (E, T): finiteness is required only where it is True."""
    if not isinstance(x, np.ndarray):
        raise SchemaError(f"{f.path}: expected a numpy array of dtype {f.dtype}, got {type(x).__name__}")
    if x.dtype != f.dtype:
        raise SchemaError(f"{f.path}: expected dtype {f.dtype}, got {x.dtype}")
    sym, want = _shape_sym(f.shape, sizes)
    if x.shape != want:
        raise SchemaError(f"{f.path}: expected shape {sym} = {want}, got {x.shape}")
    if f.dtype.kind == "f":
        bad = ~np.isfinite(x)
        if valid is not None:
            bad &= np.reshape(valid, valid.shape + (1,) * (x.ndim - 2))
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            what = "NaN" if np.isnan(x[first]) else "Inf"
            raise SchemaError(f"{f.path}: {int(bad.sum())} non-finite value(s) ({what} first at index {first})")


def _check_norms(path: str, x: np.ndarray, allow_zero: bool) -> None:
    n = np.linalg.norm(x, axis=-1)
    ok = np.abs(n - 1.0) <= UNIT_NORM_TOL
    if allow_zero:
        ok |= n <= UNIT_NORM_TOL
    if not ok.all():
        first = tuple(int(i) for i in np.argwhere(~ok)[0])
        want = "unit (or zero) vectors" if allow_zero else "unit quaternions"
        raise SchemaError(f"{path}: expected {want} (tolerance {UNIT_NORM_TOL}), norm {float(n[first])!r} at index {first}")


def validate(log: FlightLog) -> FlightLog:
    """Check ``log`` against the schema; raises ``SchemaError`` naming the field.

    Returns ``log`` unchanged (never fixes anything), so ``validate(make())`` chains.
    """
    if not isinstance(log, FlightLog):
        raise SchemaError(f"<log>: expected a cio_jax.io.FlightLog, got {type(log).__name__}")
    t = log.time
    if t is None:
        raise SchemaError("/time: missing (required)")
    if not isinstance(t, np.ndarray) or t.ndim != 2:
        raise SchemaError(f"/time: expected shape (E, T), got {getattr(t, 'shape', type(t).__name__)}")
    E, T = t.shape
    if E < 1 or T < 1:
        raise SchemaError(f"/time: expected at least one episode and one sample, got shape {t.shape}")
    sizes = {"E": E, "T": T}
    r = log.n_rotors
    if r is not None:
        sizes["R"] = r
    for f in FIELDS:
        x = getattr(log, f.attr)
        if x is None:
            if f.required:
                raise SchemaError(f"{f.path}: missing (required)")
            continue
        mask = getattr(log, MASKED[f.attr]) if f.attr in MASKED else None
        if mask is not None and (not isinstance(mask, np.ndarray) or mask.dtype != B or mask.shape != (E, T)):
            mask = None   # checked (and reported) as its own field below
        check_array(f, x, sizes, mask)
    if T > 1:
        dt = np.diff(t, axis=1)
        if not (dt > 0).all():
            e, k = (int(i) for i in np.argwhere(~(dt > 0))[0])
            raise SchemaError(f"/time: not strictly increasing in episode {e} at sample {k + 1} "
                              f"({float(t[e, k])!r} -> {float(t[e, k + 1])!r})")
    if not np.isin(log.mode, (0, 1)).all():
        bad = np.unique(log.mode[~np.isin(log.mode, (0, 1))])
        raise SchemaError(f"/mode: expected 0 (flying) or 1 (rolling), got values {bad.tolist()}")
    if log.attitude is not None:
        att = log.attitude if log.attitude_valid is None else log.attitude[log.attitude_valid][None]
        _check_norms("/imu/attitude", att, allow_zero=False)
    for data, m in (("/imu/attitude", "attitude_valid"), ("/rotor/speed", "rotor_valid"),
                    ("/encoder/counts", "encoder_valid")):
        if getattr(log, m) is not None and all(get_field(log, p) is None for p in
                                               ((data,) if m != "rotor_valid" else ("/rotor/speed", "/rotor/pwm"))):
            raise SchemaError(f"/valid/{m.split('_')[0]}: given without the data it masks")
    if log.encoder_counts is not None:
        c = log.counts_per_rev
        if isinstance(c, np.integer):
            c = int(c)
        if not isinstance(c, int) or isinstance(c, bool) or c <= 0:
            raise SchemaError(f"/encoder/counts@counts_per_rev: expected an int > 0, got {c!r}")
    elif log.counts_per_rev is not None:
        raise SchemaError("/encoder/counts@counts_per_rev: given without /encoder/counts")
    if log.truth is not None:
        if not isinstance(log.truth, Truth):
            raise SchemaError(f"/truth: expected a cio_jax.io.Truth, got {type(log.truth).__name__}")
        for f in TRUTH_FIELDS:
            x = getattr(log.truth, f.attr)
            if x is not None:
                check_array(f, x, sizes)
        if log.truth.quat is not None:
            _check_norms("/truth/quat", log.truth.quat, allow_zero=False)
        if log.truth.normal is not None:
            _check_norms("/truth/normal", log.truth.normal, allow_zero=True)
    if log.reference is not None:
        _check_reference(log.reference, sizes)
    _check_metadata(log.vehicle_toml, log.generator_json, log.source, r)
    from cio_jax.io._timing import check_plausible  # values beyond any sensor's range (docs/cli.md)

    check_plausible(log)
    return log


def _check_reference(ref: Any, sizes: dict) -> None:
    if not isinstance(ref, Reference):
        raise SchemaError(f"/reference: expected a cio_jax.io.Reference, got {type(ref).__name__}")
    if ref.source not in REFERENCE_SOURCES:
        raise SchemaError(f"/reference@source: expected one of {list(REFERENCE_SOURCES)} (motion capture, the "
                          f"flight stack's own estimate, or the GPS receiver's solution), got {ref.source!r}")
    if not isinstance(ref.label, str):
        raise SchemaError(f"/reference@label: expected a string, got {type(ref.label).__name__}")
    if not ref.present() or all(a.endswith("_valid") for a in ref.present()):
        raise SchemaError("/reference: the group holds no position, velocity or attitude")
    if ref.velocity is not None and ref.velocity_body is not None:
        raise SchemaError("/reference/velocity, /reference/velocity_body: give one reference velocity, "
                          "in the world or the body frame, not both")
    by = {f.attr: f for f in REFERENCE_FIELDS}
    for attr, mattr in REFERENCE_MASKED.items():
        x, m = getattr(ref, attr), getattr(ref, mattr)
        if m is not None:
            check_array(by[mattr], m, sizes)
        if x is None:
            continue
        f = by[attr]
        check_array(f, x, sizes, valid=None if m is None else np.zeros(m.shape[:2], bool) if m.ndim == 3 else m)
        if m is not None and m.ndim == 3:   # per component: NaN only where the component's mask is False
            bad = ~np.isfinite(x) & m
            if bad.any():
                first = tuple(int(i) for i in np.argwhere(bad)[0])
                raise SchemaError(f"{f.path}: {int(bad.sum())} non-finite value(s) where "
                                  f"/reference/{mattr} is True (first at index {first})")
    for attr, mattr in REFERENCE_MASKED.items():
        if getattr(ref, mattr) is not None and not any(getattr(ref, a) is not None for a, mm in
                                                         REFERENCE_MASKED.items() if mm == mattr):
            raise SchemaError(f"/reference/{mattr}: given without the data it masks")
    if ref.quat is not None:
        q = ref.quat if ref.quat_valid is None else ref.quat[ref.quat_valid][None]
        _check_norms("/reference/quat", q, allow_zero=False)


def _check_metadata(vehicle_toml: Any, generator_json: Any, source: Any, n_rotors: int | None) -> None:
    if not isinstance(vehicle_toml, str):
        raise SchemaError(f"/@vehicle_toml: expected a string (vehicle config TOML, or '' if unknown), "
                          f"got {type(vehicle_toml).__name__}")
    if vehicle_toml:
        from cio_jax.model import loads

        try:
            cfg = loads(vehicle_toml, source="/@vehicle_toml")
        except ConfigError as e:
            raise SchemaError(f"/@vehicle_toml: not a valid vehicle config ({e})") from None
        if n_rotors is not None and n_rotors != cfg.n_rotors:
            raise SchemaError(f"/rotor: {n_rotors} rotor columns but the vehicle config "
                              f"({cfg.name!r}) has {cfg.n_rotors} rotors")
    if not isinstance(generator_json, str):
        raise SchemaError(f"/@generator_json: expected a JSON string, got {type(generator_json).__name__}")
    try:
        json.loads(generator_json)
    except json.JSONDecodeError as e:
        raise SchemaError(f"/@generator_json: not valid JSON ({e})") from None
    if not isinstance(source, str) or not source:
        raise SchemaError(f"/@source: expected a non-empty string ('sim', 'ulog', 'rosbag', 'csv', ...), "
                          f"got {source!r}")


# --------------------------------------------------------------------------- require

_REQUIRE_ALIASES = {
    "rotor": ("/rotor/speed", "/rotor/pwm"),
    "imu": ("/imu/accel",),  # accel and gyro are both required by the schema
    "encoder": ("/encoder/counts",),
    "attitude": ("/imu/attitude",),
}


def require(log: FlightLog, *what: str, purpose: str | None = None) -> None:
    """Fail with a ``SchemaError`` naming what is missing for a consumer.

    Each item of ``what`` is a path (``"/rotor/speed"``, ``"truth/contact_force"``),
    a group alias (``"rotor"``: rotor speed **or** PWM; ``"imu"``; ``"encoder"``;
    ``"attitude"``; ``"truth"``: any truth) or ``"vehicle"`` (a vehicle config).
    """
    why = f" (needed for {purpose})" if purpose else ""
    for item in what:
        key = item if item.startswith("/") else "/" + item
        name = key.strip("/")
        if name == "vehicle":
            if not log.vehicle_toml:
                raise SchemaError(f"/@vehicle_toml: the log has no vehicle config{why}; "
                                  "give one (e.g. --vehicle FILE)")
            continue
        if name == "truth":
            if log.truth is None or not log.truth.present():
                raise SchemaError(f"/truth: the log has no ground truth{why}")
            continue
        paths = _REQUIRE_ALIASES.get(name, (key,))
        for p in paths:
            if p not in BY_PATH:
                raise SchemaError(f"require: unknown field {item!r}; expected a schema path "
                                  f"({', '.join(BY_PATH)}) or one of {sorted(_REQUIRE_ALIASES) + ['truth', 'vehicle']}")
        if not any(get_field(log, p) is not None for p in paths):
            names = " or ".join(paths)
            raise SchemaError(f"{names}: missing from the log (source {log.source!r}){why}")


def get_field(log: FlightLog, path: str):
    """The array at schema ``path`` (None if absent)."""
    f = BY_PATH[path]
    if path.startswith("/truth/"):
        return None if log.truth is None else getattr(log.truth, f.attr)
    if path.startswith("/reference/"):
        return None if log.reference is None else getattr(log.reference, f.attr)
    return getattr(log, f.attr)


def present_fields(log: FlightLog) -> tuple[Field, ...]:
    return tuple(f for f in ALL_FIELDS if get_field(log, f.path) is not None)


def concat(logs: Sequence[FlightLog]) -> FlightLog:
    """Stack logs with the same fields, T and metadata on the episode axis."""
    logs = list(logs)
    if not logs:
        raise SchemaError("concat: no logs given")
    first = logs[0]
    sig = _signature(first)
    for i, lg in enumerate(logs[1:], 1):
        _check_compatible(sig, lg, f"concat: log {i}")
    kw = {}
    for f in FIELDS:
        x = getattr(first, f.attr)
        kw[f.attr] = None if x is None else np.concatenate([getattr(lg, f.attr) for lg in logs], axis=0)
    truth = None
    if first.truth is not None:
        truth = Truth(**{f.attr: (None if getattr(first.truth, f.attr) is None else
                                  np.concatenate([getattr(lg.truth, f.attr) for lg in logs], axis=0))
                         for f in TRUTH_FIELDS})
    ref = None
    if first.reference is not None:
        ref = dataclasses.replace(first.reference, **{
            f.attr: (None if getattr(first.reference, f.attr) is None else
                     np.concatenate([getattr(lg.reference, f.attr) for lg in logs], axis=0))
            for f in REFERENCE_FIELDS})
    return dataclasses.replace(first, **kw, truth=truth, reference=ref)


def _signature(log: FlightLog) -> dict:
    """What must agree between chunks of one file."""
    return {
        "fields": tuple(f.path for f in present_fields(log)),
        "T": log.n_steps,
        "R": log.n_rotors,
        "counts_per_rev": log.counts_per_rev,
        "truth": log.truth is not None,
        "reference": None if log.reference is None else (log.reference.source, log.reference.label),
        "vehicle_toml": log.vehicle_toml,
        "generator_json": log.generator_json,
        "source": log.source,
    }


def _check_compatible(sig: dict, log: FlightLog, where: str) -> None:
    other = _signature(log)
    for k, v in sig.items():
        if other[k] != v:
            if k == "fields":
                a, b = set(v), set(other[k])
                raise SchemaError(f"{where}: fields differ from the first chunk "
                                  f"(missing {sorted(a - b)}, extra {sorted(b - a)})")
            if k in ("vehicle_toml", "generator_json"):
                raise SchemaError(f"{where}: /@{k} differs from the first chunk")
            raise SchemaError(f"{where}: {k} = {other[k]!r} differs from the first chunk ({v!r})")


def iter_fields(log: FlightLog) -> Iterable[tuple[Field, np.ndarray]]:
    for f in present_fields(log):
        yield f, get_field(log, f.path)
