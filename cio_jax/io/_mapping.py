"""Import mappings: which topic/column feeds which schema field, with units, axis maps
and resampling.  Shared by the ULog, blackbox, ROS-bag and CSV importers (docs/sysid.md);
the resampling itself is ``cio_jax.io._resample.build_log``.

A mapping is a small TOML file::

    format = "ulog"            # ulog | rosbag | csv
    rate_hz = 100.0            # output grid; omit to use the reference stream's stamps
    reference = "gyro"         # the stream whose time span/stamps define the grid
    max_gap_s = 0.5            # largest gap allowed in a linearly interpolated stream
    vehicle = ""               # vehicle TOML (path relative to this file, "builtin"), or "" = unknown

    [streams.accel]            # one table per schema field (names below)
    topic = "sensor_combined"  # ULog message (":N" picks multi_id N), bag topic; CSV: unused
    fields = ["accelerometer_m_s2[0]", "accelerometer_m_s2[1]", "accelerometer_m_s2[2]"]
    time = "timestamp"         # ULog field / CSV column / bag: "header" or "bag"
    time_scale = 1e-6          # raw time units -> s
    units = "m/s^2"            # or scale = 1.0 (a number or one per field): raw * scale = SI
    axes = ["x", "-y", "-z"]   # output axis i = sign * input component (FRD -> FLU)

Stream names: ``accel``, ``gyro`` (required), ``attitude``, ``rotor_speed``,
``rotor_pwm``, ``encoder``, ``mode``, and the reference trajectory (``/reference``,
docs/schema.md): ``reference_position`` (world frame), ``reference_velocity``
(``frame = "world"`` or ``"body"``, required), ``reference_attitude`` (as
``attitude``).  Each reference stream must say what it is, ``source = "mocap"``,
``"estimate"`` (the flight stack's own estimate, e.g. PX4's
``vehicle_local_position``) or ``"gps"`` (the receiver's own solution, e.g. PX4's
``vehicle_gps_position`` velocity), and may give a ``label`` (default: its topic or
columns); all of a mapping's reference streams share one source and label.
``valid`` names flag fields/columns/attribute paths (ULog, CSV, bags; one for every
component, or one per field) whose zero marks a sample invalid (PX4's ``v_xy_valid``): masked, like non-finite
reference values and reference gaps longer than ``max_gap_s``.  Attitude takes ``world_axes``/``body_axes``
(frame maps of the input world and body frames onto ours) and ``order`` ("wxyz"
or "xyzw").  ``encoder`` takes ``counts_per_rev``.  Each stream may set
``interp`` ("linear", "previous" or "nearest"); defaults: linear for IMU, attitude
and rotor speed, previous (zero-order hold) for PWM, encoder counts and mode.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.io._fields import REFERENCE_SOURCES
from cio_jax.model import BUILTIN, load, read_text


FORMATS = ("ulog", "rosbag", "csv", "blackbox")

# stream name -> (number of components or None = any, default interp, schema units, FlightLog attr)
STREAMS: dict[str, tuple[int | None, str, str, str]] = {
    "accel": (3, "linear", "m/s^2", "accel"),
    "gyro": (3, "linear", "rad/s", "gyro"),
    "attitude": (4, "nlerp", "1", "attitude"),
    "rotor_speed": (None, "linear", "rev/s", "rotor_speed"),
    "rotor_pwm": (None, "previous", "us", "rotor_pwm"),
    "encoder": (2, "previous", "count", "encoder_counts"),
    "mode": (1, "previous", "1", "mode"),
    "reference_position": (3, "linear", "m", "position"),
    "reference_velocity": (3, "linear", "m/s", "velocity"),
    "reference_attitude": (4, "nlerp", "1", "quat"),
}
REFERENCE_STREAMS = ("reference_position", "reference_velocity", "reference_attitude")
ATTITUDE_STREAMS = ("attitude", "reference_attitude")
REQUIRED_STREAMS = ("accel", "gyro")
INTERPS = ("linear", "previous", "nearest", "nlerp")

# Known unit conversions to the schema's units: (schema units, given units) -> factor.
UNIT_FACTORS: dict[tuple[str, str], float] = {
    ("m/s^2", "m/s^2"): 1.0, ("m/s^2", "g"): 9.80665, ("m/s^2", "mg"): 9.80665e-3,
    ("rad/s", "rad/s"): 1.0, ("rad/s", "deg/s"): math.pi / 180.0, ("rad/s", "mrad/s"): 1e-3,
    ("rev/s", "rev/s"): 1.0, ("rev/s", "rpm"): 1.0 / 60.0, ("rev/s", "rad/s"): 1.0 / (2.0 * math.pi),
    ("us", "us"): 1.0, ("us", "ms"): 1e3, ("us", "s"): 1e6,
    ("count", "count"): 1.0, ("count", "rev"): None,  # rev -> counts needs counts_per_rev
    ("count", "rad"): None,
    ("1", "1"): 1.0,
    ("m", "m"): 1.0, ("m", "cm"): 1e-2, ("m", "mm"): 1e-3,
    ("m/s", "m/s"): 1.0, ("m/s", "cm/s"): 1e-2, ("m/s", "mm/s"): 1e-3, ("m/s", "km/h"): 1.0 / 3.6,
}

_AXES = {"x": 0, "y": 1, "z": 2}
_STREAM_KEYS = {"topic", "fields", "time", "time_scale", "scale", "units", "axes", "interp",
                "world_axes", "body_axes", "order", "counts_per_rev", "offset", "optional", "required",
                "source", "label", "frame", "valid"}
_TOP_KEYS = {"format", "rate_hz", "reference", "max_gap_s", "vehicle", "source", "streams", "description",
             "csv", "start_s", "end_s"}


@dataclasses.dataclass(frozen=True)
class StreamMap:
    """One mapped stream of an ``ImportMapping``: where its samples are in the source
    (topic, fields, time field and scale), how they become SI units and our frames
    (scale, offset, axis maps, quaternion order), how they are resampled (interp),
    and, for reference streams, what the reference is (source, label, frame, flags).
    """
    name: str
    topic: str
    fields: tuple[str, ...]
    time: str | None
    time_scale: float
    scale: np.ndarray           # (k,)
    offset: np.ndarray          # (k,), subtracted after scaling
    axes: np.ndarray | None     # (3, 3) signed permutation, v_out = A v_in
    interp: str
    world_axes: np.ndarray | None = None
    body_axes: np.ndarray | None = None
    order: str = "wxyz"
    counts_per_rev: int | None = None
    # optional: a topic/column absent from the log is skipped (and reported), not an error.
    # required: the stream must cover the IMU's whole span (else the import fails naming
    # it); otherwise samples outside its span are NaN-filled and masked (/valid/...).
    optional: bool = False
    required: bool = False
    # reference streams: what the reference is ("mocap" | "estimate"), where from, its
    # frame (velocity: "world" | "body"), and validity-flag fields (one per field, or one)
    source: str | None = None
    label: str = ""
    frame: str = "world"
    valid: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class ImportMapping:
    """A parsed import mapping (docs/sysid.md): the format, the streams by name, the
    output grid (``rate_hz``, ``reference``, ``start_s``/``end_s``, ``max_gap_s``), the
    vehicle config text to store, the log's ``source``, the CSV options, the parsed
    TOML (``raw``, stored in ``generator_json``) and where it came from (``origin``).
    """
    format: str
    streams: dict[str, StreamMap]
    rate_hz: float | None
    reference: str
    max_gap_s: float | None
    vehicle_toml: str
    source: str
    start_s: float | None
    end_s: float | None
    csv: dict
    raw: dict                    # the parsed TOML, stored in generator_json
    origin: str



def _axis_matrix(key: str, v: Any) -> np.ndarray:
    if not isinstance(v, list) or len(v) != 3:
        raise ConfigError(f"{key}: expected 3 axis names such as [\"x\", \"-y\", \"-z\"], got {v!r}")
    A = np.zeros((3, 3))
    for i, s in enumerate(v):
        if not isinstance(s, str) or s.lstrip("+-") not in _AXES or len(s) > 2:
            raise ConfigError(f"{key}[{i}]: expected 'x', 'y', 'z' with an optional sign, got {s!r}")
        A[i, _AXES[s.lstrip("+-")]] = -1.0 if s.startswith("-") else 1.0
    if abs(abs(np.linalg.det(A)) - 1.0) > 1e-12:
        raise ConfigError(f"{key}: {v!r} uses an input axis twice")
    return A


def _number(key: str, v: Any, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise ConfigError(f"{key}: expected a finite number{' > 0' if positive else ''}, got {v!r}")
    return float(v)


def _parse_stream(fmt: str, name: str, d: Any, where: str) -> StreamMap:
    key = f"{where}streams.{name}"
    if not isinstance(d, dict):
        raise ConfigError(f"{key}: expected a table")
    unknown = sorted(set(d) - _STREAM_KEYS)
    if unknown:
        raise ConfigError(f"{key}.{unknown[0]}: unknown key; expected one of {sorted(_STREAM_KEYS)}")
    n, interp_default, units, _ = STREAMS[name]
    topic = d.get("topic", "")
    if fmt in ("ulog", "rosbag") and (not isinstance(topic, str) or not topic):
        raise ConfigError(f"{key}.topic: expected the {'ULog message' if fmt == 'ulog' else 'bag topic'} name")
    fields = d.get("fields")
    if not isinstance(fields, list) or not fields or not all(isinstance(f, str) and f for f in fields):
        raise ConfigError(f"{key}.fields: expected a list of field/column names, got {fields!r}")
    if n is not None and len(fields) != n:
        raise ConfigError(f"{key}.fields: expected {n} names for {name}, got {len(fields)}")
    k = len(fields)
    default_time = {"ulog": "timestamp", "rosbag": "header", "csv": None, "blackbox": "time"}[fmt]
    time = d.get("time", default_time)
    if fmt == "csv" and time is None:
        time = None  # from the [csv] table
    if time is not None and not isinstance(time, str):
        raise ConfigError(f"{key}.time: expected a string, got {time!r}")
    if fmt == "rosbag" and time not in ("header", "bag"):
        raise ConfigError(f"{key}.time: expected 'header' (header.stamp) or 'bag' (receive time), got {time!r}")
    time_scale = _number(f"{key}.time_scale", d.get("time_scale", {"ulog": 1e-6, "rosbag": 1.0, "csv": 1.0, "blackbox": 1e-6}[fmt]),
                         positive=True)
    counts_per_rev = None
    if name == "encoder":
        c = d.get("counts_per_rev")
        if isinstance(c, bool) or not isinstance(c, int) or c <= 0:
            raise ConfigError(f"{key}.counts_per_rev: expected an int > 0, got {c!r}")
        counts_per_rev = c
    if "scale" in d and "units" in d:
        raise ConfigError(f"{key}: give either scale or units, not both")
    if "units" in d:
        u = d["units"]
        if (units, u) not in UNIT_FACTORS:
            known = sorted(g for (s, g) in UNIT_FACTORS if s == units)
            raise ConfigError(f"{key}.units: cannot convert {u!r} to {units!r}; known: {known} (or give scale)")
        f = UNIT_FACTORS[(units, u)]
        if f is None:  # angle -> counts
            f = counts_per_rev if u == "rev" else counts_per_rev / (2.0 * math.pi)
        scale = np.full(k, f)
    else:
        s = d.get("scale", 1.0)
        if isinstance(s, list):
            if len(s) != k:
                raise ConfigError(f"{key}.scale: expected one number or {k}, got {len(s)}")
            scale = np.array([_number(f"{key}.scale[{i}]", x) for i, x in enumerate(s)])
        else:
            scale = np.full(k, _number(f"{key}.scale", s))
    o = d.get("offset", 0.0)
    if isinstance(o, list):
        if len(o) != k:
            raise ConfigError(f"{key}.offset: expected one number or {k}, got {len(o)}")
        offset = np.array([_number(f"{key}.offset[{i}]", x) for i, x in enumerate(o)])
    else:
        offset = np.full(k, _number(f"{key}.offset", o))
    axes = None
    if "axes" in d:
        if k != 3 or name in ATTITUDE_STREAMS:
            raise ConfigError(f"{key}.axes: only for 3-vector streams (accel, gyro, reference_position, "
                              "reference_velocity); attitude takes world_axes and body_axes")
        axes = _axis_matrix(f"{key}.axes", d["axes"])
    wa = ba = None
    order = "wxyz"
    if name in ATTITUDE_STREAMS:
        wa = _axis_matrix(f"{key}.world_axes", d["world_axes"]) if "world_axes" in d else np.eye(3)
        ba = _axis_matrix(f"{key}.body_axes", d["body_axes"]) if "body_axes" in d else np.eye(3)
        order = d.get("order", "wxyz")
        if order not in ("wxyz", "xyzw"):
            raise ConfigError(f"{key}.order: expected 'wxyz' or 'xyzw', got {order!r}")
    else:
        for bad in ("world_axes", "body_axes", "order"):
            if bad in d:
                raise ConfigError(f"{key}.{bad}: only for the attitude streams (attitude, reference_attitude)")
    interp = d.get("interp", interp_default)
    if interp not in INTERPS:
        raise ConfigError(f"{key}.interp: expected one of {INTERPS}, got {interp!r}")
    if name in ("encoder", "mode") and interp in ("linear", "nlerp"):
        raise ConfigError(f"{key}.interp: {name} is integer-valued; use 'previous' or 'nearest'")
    flags = {}
    for flag in ("optional", "required"):
        v = d.get(flag, False)
        if not isinstance(v, bool):
            raise ConfigError(f"{key}.{flag}: expected true or false, got {v!r}")
        flags[flag] = v
    if name in REQUIRED_STREAMS and flags["optional"]:
        raise ConfigError(f"{key}.optional: the IMU streams accel and gyro cannot be optional")
    ref: dict[str, Any] = {}
    if name in REFERENCE_STREAMS:
        src = d.get("source")
        if src not in REFERENCE_SOURCES:
            raise ConfigError(f"{key}.source: expected 'mocap' (motion capture), 'estimate' (the flight stack's "
                              f"own state estimate, e.g. PX4 vehicle_local_position) or 'gps' (the GPS receiver's "
                              f"own solution, e.g. PX4 vehicle_gps_position), got {src!r}")
        label = d.get("label", "")
        if not isinstance(label, str):
            raise ConfigError(f"{key}.label: expected a string, got {label!r}")
        frame = d.get("frame")
        if name == "reference_velocity":
            if frame not in ("world", "body"):
                raise ConfigError(f"{key}.frame: expected 'world' or 'body' (the frame the velocity is expressed "
                                  f"in), got {frame!r}")
        elif frame not in (None, "world" if name == "reference_position" else "world-from-body"):
            raise ConfigError(f"{key}.frame: {name} is always in the "
                              f"{'world frame' if name == 'reference_position' else 'world-from-body frame'}")
        valid = d.get("valid", [])
        if isinstance(valid, str):
            valid = [valid]
        if not isinstance(valid, list) or not all(isinstance(v, str) and v for v in valid) or \
                len(valid) not in (0, 1, k):
            raise ConfigError(f"{key}.valid: expected a flag field name, or one per field ({k}), got {valid!r}")
        if valid and name == "reference_attitude" and len(set(valid)) > 1:
            raise ConfigError(f"{key}.valid: an attitude is valid or not as a whole: give one flag")
        ref = dict(source=src, label=label, frame=frame or "world", valid=tuple(valid))
    else:
        for bad in ("source", "label", "frame", "valid"):
            if bad in d:
                raise ConfigError(f"{key}.{bad}: only for the reference streams {list(REFERENCE_STREAMS)}")
    return StreamMap(name, topic, tuple(fields), time, time_scale, scale, offset, axes, interp, wa, ba, order,
                     counts_per_rev, **flags, **ref)


def parse_mapping(data: Mapping[str, Any], *, origin: str = "<mapping>", base_dir: Path | None = None,
                  format: str | None = None) -> ImportMapping:
    """Validate a parsed mapping.

    Args:
        data: the mapping as a dict (parsed TOML).
        origin: where it came from, prefixed to errors and stored in the log.
        base_dir: the directory a relative ``vehicle`` path is resolved in.
        format: the importer's format; the mapping must agree (or omit ``format``).

    Returns:
        The ``ImportMapping``.

    Raises:
        ConfigError: an unknown or invalid key (names it).
    """
    where = f"{origin}: "
    if not isinstance(data, dict):
        raise ConfigError(f"{where}expected a table")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ConfigError(f"{where}{unknown[0]}: unknown key; expected one of {sorted(_TOP_KEYS)}")
    fmt = data.get("format", format)
    if fmt not in FORMATS:
        raise ConfigError(f"{where}format: expected one of {FORMATS}, got {fmt!r}")
    if format is not None and fmt != format:
        raise ConfigError(f"{where}format: the mapping is for {fmt!r}, but the importer is {format!r}")
    streams_raw = data.get("streams")
    if not isinstance(streams_raw, dict):
        raise ConfigError(f"{where}streams: missing table (one [streams.NAME] per schema field)")
    unknown = sorted(set(streams_raw) - set(STREAMS))
    if unknown:
        raise ConfigError(f"{where}streams.{unknown[0]}: unknown stream; expected one of {list(STREAMS)}")
    for r in REQUIRED_STREAMS:
        if r not in streams_raw:
            raise ConfigError(f"{where}streams.{r}: missing (the IMU streams accel and gyro are required)")
    streams = {n: _parse_stream(fmt, n, d, where) for n, d in streams_raw.items()}
    refs = [streams[n] for n in REFERENCE_STREAMS if n in streams]
    for sm in refs[1:]:
        for attr in ("source", "label"):
            if getattr(sm, attr) != getattr(refs[0], attr):
                raise ConfigError(f"{where}streams.{sm.name}.{attr}: {getattr(sm, attr)!r} differs from "
                                  f"streams.{refs[0].name}.{attr} ({getattr(refs[0], attr)!r}); a log has one "
                                  "reference: give its streams one source and label")
    if data.get("reference") in REFERENCE_STREAMS:
        raise ConfigError(f"{where}reference: the grid follows an IMU stream, not {data.get('reference')!r}")
    rate = data.get("rate_hz")
    rate = None if rate is None else _number(f"{where}rate_hz", rate, positive=True)
    ref = data.get("reference", "gyro")
    if ref not in streams:
        raise ConfigError(f"{where}reference: expected one of the mapped streams {list(streams)}, got {ref!r}")
    gap = data.get("max_gap_s", 0.5)
    gap = None if gap is False else _number(f"{where}max_gap_s", gap, positive=True)
    vehicle = data.get("vehicle", "")
    if not isinstance(vehicle, str):
        raise ConfigError(f"{where}vehicle: expected a path, 'builtin' or '', got {vehicle!r}")
    vehicle_toml = ""
    if vehicle:
        if vehicle == "builtin":
            vehicle_toml = load(None).to_toml()
        elif vehicle in BUILTIN:
            vehicle_toml = load(vehicle).to_toml()
        else:
            p = Path(vehicle)
            if not p.is_absolute() and base_dir is not None:
                p = base_dir / p
            if not p.is_file():
                raise ConfigError(f"{where}vehicle: no such file {str(p)!r}")
            vehicle_toml = load(p).to_toml()
    source = data.get("source", fmt)
    if not isinstance(source, str) or not source:
        raise ConfigError(f"{where}source: expected a non-empty string")
    csv = data.get("csv", {})
    if not isinstance(csv, dict):
        raise ConfigError(f"{where}csv: expected a table")
    if fmt != "csv" and csv:
        raise ConfigError(f"{where}csv: only for format = 'csv'")
    if fmt == "csv":
        unknown = sorted(set(csv) - {"time", "time_scale", "delimiter"})
        if unknown:
            raise ConfigError(f"{where}csv.{unknown[0]}: unknown key; expected time, time_scale, delimiter")
        if not isinstance(csv.get("time"), str):
            raise ConfigError(f"{where}csv.time: expected the name of the time column")
    start = data.get("start_s")
    end = data.get("end_s")
    start = None if start is None else _number(f"{where}start_s", start)
    end = None if end is None else _number(f"{where}end_s", end)
    return ImportMapping(fmt, streams, rate, ref, gap, vehicle_toml, source, start, end, dict(csv), dict(data), origin)


def load_mapping(path: str | Path, *, format: str | None = None) -> ImportMapping:
    """Read and validate a mapping TOML file.

    Args:
        path: the mapping file.
        format: the importer's format; the mapping must agree.

    Returns:
        The ``ImportMapping``.

    Raises:
        ConfigError: no such file (field ``mapping``), not UTF-8 or not TOML, or an
            invalid key (names it).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"no such file {str(p)!r}", field="mapping")
    try:
        data = tomllib.loads(read_text(p, "mapping config"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None
    return parse_mapping(data, origin=str(p), base_dir=p.parent, format=format)


def builtin_mapping(name: str) -> Path:
    """Path of a shipped example mapping (``data/mappings/NAME.toml``).

    Args:
        name: the mapping's name, e.g. "px4_ulog".

    Returns:
        The file's path.

    Raises:
        ConfigError: no built-in mapping of that name.
    """
    p = Path(str(importlib.resources.files("cio_jax._data").joinpath(f"mappings/{name}.toml")))
    if not p.is_file():
        raise ConfigError(f"mapping {name!r}: no built-in mapping data/mappings/{name}.toml")
    return p
