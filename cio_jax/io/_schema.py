"""The flight-log containers: ``FlightLog``, ``Truth`` and ``Reference`` (frozen
dataclasses of numpy arrays), field access, ``require`` and ``concat``.  See
docs/schema.md for the table (``cio_jax.io._fields``).

Containers are host data, not pytrees: they carry strings and optional fields, and
must not cross ``jax.jit``; estimators take the arrays they need.  Consumers that
need an optional field call ``require(log, ...)``, which fails with a message naming
what is missing.  Checking a log against the schema is ``validate``
(``cio_jax.io._validate``): it never fixes anything.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Iterable, Sequence

import numpy as np

from cio_jax.errors import SchemaError
from cio_jax.io._fields import (
    BY_PATH,
    FIELDS,
    MASKED,
    REFERENCE_FIELDS,
    REFERENCE_MASKED,
    REFERENCE_SOURCE_NAMES,
    TRUTH_FIELDS,
    ALL_FIELDS,
    Field,
)
from cio_jax.model import loads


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
    aero_force: np.ndarray | None = None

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
        """A reference field as float data, NaN where its mask is False.

        Args:
            attr: "position", "velocity", "velocity_body" or "quat".

        Returns:
            The float64 array, or None if the reference has no such field.
        """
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
        """Some episodes of the log (the E axis is kept).

        Args:
            idx: an int, a slice, or a sequence of ints (or a boolean mask).

        Returns:
            The selected ``FlightLog`` (truth and reference selected alike).

        Raises:
            SchemaError: another kind of index.
        """
        idx = _episode_index(idx)
        kw = {f.attr: _take(getattr(self, f.attr), idx) for f in FIELDS}
        return dataclasses.replace(
            self, **kw, truth=None if self.truth is None else self.truth.episodes(idx),
            reference=None if self.reference is None else self.reference.episodes(idx))

    __getitem__ = episodes

    def windows(self, n_steps: int) -> "FlightLog":
        """Every episode cut into consecutive windows of ``n_steps`` samples.

        (E, T, ...) -> (E * (T // n_steps), n_steps, ...), episode by episode, the last
        ``T % n_steps`` samples of each dropped.  For tuning and evaluating on one long
        flight: a validation split needs more than one episode.  Times stay those of
        the source.

        Args:
            n_steps: samples per window (an int >= 2).

        Returns:
            The windowed ``FlightLog``.

        Raises:
            SchemaError: ``n_steps`` is not an int >= 2, or longer than the log.
        """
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
        """A copy with fields changed (not validated: call ``validate``).

        Args:
            **changes: field name -> new value.

        Returns:
            The new ``FlightLog``.
        """
        return dataclasses.replace(self, **changes)

    def valid_data(self, attr: str):
        """A masked stream as float data with NaN wherever its ``/valid`` mask is False.

        Consumers call this rather than reading the raw field, so a sample outside a
        late or early-ending topic's span never reaches a filter (the estimators skip
        non-finite samples), whatever value the importer left there.

        Args:
            attr: "attitude", "rotor_speed" or "rotor_pwm".

        Returns:
            The float64 array, or None when the log has no such stream.

        Raises:
            SchemaError: another attribute.
        """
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
        """The vehicle config stored with the log.

        Returns:
            The ``VehicleConfig`` parsed from ``vehicle_toml``.

        Raises:
            SchemaError: the log has no vehicle config.
        """
        require(self, "vehicle")
        return loads(self.vehicle_toml, source="log vehicle_toml")

    def generator(self) -> Any:
        """What produced the log.

        Returns:
            ``generator_json`` parsed.
        """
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


# --------------------------------------------------------------------------- require

_REQUIRE_ALIASES = {
    "rotor": ("/rotor/speed", "/rotor/pwm"),
    "imu": ("/imu/accel",),  # accel and gyro are both required by the schema
    "encoder": ("/encoder/counts",),
    "attitude": ("/imu/attitude",),
}


def require(log: FlightLog, *what: str, purpose: str | None = None) -> None:
    """Fail with a ``SchemaError`` naming what is missing for a consumer.

    Args:
        log: the log.
        *what: each a path (``"/rotor/speed"``, ``"truth/contact_force"``), a group
            alias (``"rotor"``: rotor speed **or** PWM; ``"imu"``; ``"encoder"``;
            ``"attitude"``; ``"truth"``: any truth) or ``"vehicle"`` (a vehicle config).
        purpose: what needs them, named in the error.

    Raises:
        SchemaError: a required item is absent (names it), or an unknown item.
    """
    why = f" (needed for {purpose})" if purpose else ""
    for item in what:
        key = item if item.startswith("/") else "/" + item
        name = key.strip("/")
        if name == "vehicle":
            if not log.vehicle_toml:
                raise SchemaError(f"/@vehicle_toml: the log has no vehicle config{why}; "
                                  "give one (e.g. vehicle=FILE)")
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
    """The array at a schema path.

    Args:
        log: the log.
        path: a schema path (``FIELDS``, ``TRUTH_FIELDS``, ``REFERENCE_FIELDS``).

    Returns:
        The array, or None if the log does not hold it.
    """
    f = BY_PATH[path]
    if path.startswith("/truth/"):
        return None if log.truth is None else getattr(log.truth, f.attr)
    if path.startswith("/reference/"):
        return None if log.reference is None else getattr(log.reference, f.attr)
    return getattr(log, f.attr)


def present_fields(log: FlightLog) -> tuple[Field, ...]:
    """The schema fields the log holds.

    Args:
        log: the log.

    Returns:
        The ``Field`` of every array present, in file order.
    """
    return tuple(f for f in ALL_FIELDS if get_field(log, f.path) is not None)


def concat(logs: Sequence[FlightLog]) -> FlightLog:
    """Stack logs with the same fields, T and metadata on the episode axis.

    Args:
        logs: the logs, in order.

    Returns:
        One log holding every episode.

    Raises:
        SchemaError: no logs, or logs whose fields, sizes or metadata differ.
    """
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
    """The fields the log holds with their arrays.

    Args:
        log: the log.

    Returns:
        An iterator of ``(Field, array)`` in file order.
    """
    for f in present_fields(log):
        yield f, get_field(log, f.path)
