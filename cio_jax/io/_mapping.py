"""Import mappings: which topic/column feeds which schema field, with units, axis maps
and resampling.  Shared by the ULog, ROS-bag and CSV importers (docs/sysid.md).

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
import json
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cio_jax import geometry
from cio_jax.errors import ConfigError, LogImportError
from cio_jax.io._schema import FlightLog, validate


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
        from cio_jax.io._schema import REFERENCE_SOURCES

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
    """Validate a parsed mapping (``ConfigError`` names the key)."""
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
        from cio_jax.model import load

        from cio_jax.model.config import BUILTIN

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


from cio_jax.model._validate import read_text  # noqa: E402  (UTF-8 check naming the file)


def load_mapping(path: str | Path, *, format: str | None = None) -> ImportMapping:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--mapping: no such file {str(p)!r}")
    try:
        data = tomllib.loads(read_text(p, "mapping config"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None
    return parse_mapping(data, origin=str(p), base_dir=p.parent, format=format)


def builtin_mapping(name: str) -> Path:
    """Path of a shipped example mapping (``data/mappings/NAME.toml``)."""
    import importlib.resources

    p = Path(str(importlib.resources.files("cio_jax._data").joinpath(f"mappings/{name}.toml")))
    if not p.is_file():
        raise ConfigError(f"mapping {name!r}: no built-in mapping data/mappings/{name}.toml")
    return p


# --------------------------------------------------------------------------- resampling

@dataclasses.dataclass
class RawStream:
    """Samples of one stream as read from the source: t (N,) [s], values (N, k) raw units."""

    name: str
    label: str          # "topic 'x'" / "column 'y'" for messages
    t: np.ndarray
    values: np.ndarray
    valid: np.ndarray | None = None   # (N, k) bool, reference streams' validity flags (True = valid)


_quat_to_matrix = geometry.quat_to_rot
_matrix_to_quat = geometry.rot_to_quat


def convert_attitude(q: np.ndarray, world_axes: np.ndarray, body_axes: np.ndarray) -> np.ndarray:
    """Re-express world-from-body quaternions: R_out = W R_in B^T (W, B: axis maps
    v_out = W v_in of the world and body frames).  Output sign is made continuous."""
    R = world_axes @ _quat_to_matrix(q) @ body_axes.T
    out = _matrix_to_quat(R)
    return _sign_continuous(out)


def _sign_continuous(q: np.ndarray) -> np.ndarray:
    if len(q) == 0:
        return q
    d = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.concatenate([[1.0], np.where(d < 0, -1.0, 1.0)])
    return q * np.cumprod(flips)[:, None]


def _interp(t_src: np.ndarray, v: np.ndarray, t: np.ndarray, how: str) -> np.ndarray:
    if how == "linear" or how == "nlerp":
        out = np.stack([np.interp(t, t_src, v[:, j]) for j in range(v.shape[1])], axis=-1)
        if how == "nlerp":
            out /= np.linalg.norm(out, axis=-1, keepdims=True)
        return out
    i = np.searchsorted(t_src, t, side="right") - 1           # last sample with t_src <= t
    i = np.clip(i, 0, len(t_src) - 1)
    if how == "nearest":
        j = np.clip(i + 1, 0, len(t_src) - 1)
        i = np.where(np.abs(t_src[j] - t) < np.abs(t - t_src[i]), j, i)
    return v[i]


# stream name -> the /valid/<name> mask that covers it
VALID_NAME = {"attitude": "attitude", "rotor_speed": "rotor", "rotor_pwm": "rotor", "encoder": "encoder",
              "mode": "mode"}


def _reference_on_grid(name, t, x, okr, grid, how, max_gap_s, notes, lost, label):
    """A reference stream on the grid and its (n, k) validity: inside the stream's span,
    both bracketing source samples valid (linear interpolation never mixes in an invalid
    one), and no source gap longer than ``max_gap_s`` bridged (masked, not refused)."""
    i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
    j = np.clip(i + 1, 0, len(t) - 1)
    h = float(np.median(np.diff(t)))
    inside = (grid >= t[0] - 0.5 * h) & (grid <= t[-1] + 0.5 * h)
    span = t[j] - t[i]
    frac_next = np.where(span > 0, (grid - t[i]) / np.where(span > 0, span, 1.0), 0.0)
    uses_next = frac_next > 1e-9            # a grid point on a source sample uses that sample alone
    ok = okr[i] & (okr[j] | ~uses_next[:, None]) & inside[:, None]
    gaps = 0
    if max_gap_s is not None:
        wide = (span > max_gap_s) & uses_next
        gaps = int(wide.sum())
        ok &= ~wide[:, None]
    frac = ok.mean(axis=0)
    notes[name]["valid_fraction"] = [float(f) for f in frac]
    if not ok.all():
        why = []
        if not inside.all():
            why.append(f"covers {100 * inside.mean():.1f} % of the IMU span")
        if gaps:
            why.append(f"{gaps} grid sample(s) in gaps longer than max_gap_s")
        axes_names = "wxyz" if name == "reference_attitude" else "xyz"
        nbad = (~okr).sum(axis=0)
        if name == "reference_attitude" and nbad.any():
            why.append(f"{int(nbad[0])} of {len(t)} source samples flagged invalid or non-finite")
        elif nbad.any():
            why.append(", ".join(f"{axes_names[c]} invalid in {int(nbad[c])}" for c in range(len(nbad)) if nbad[c])
                       + f" of {len(t)} source samples (flags or non-finite values)")
        lost.append(f"{label} (stream {name}): {', '.join(why) or 'partly invalid'} (there: NaN, masked in "
                    f"/reference/*_valid)")
    return x, ok


def imu_rate(t: np.ndarray) -> float:
    """The output rate chosen from IMU stamps: 1 / median interval, rounded to a whole
    number of Hz (to 0.1 Hz below 10 Hz)."""
    r = 1.0 / float(np.median(np.diff(t)))
    return float(round(r)) if r >= 10 else round(r, 1)


def build_log(mapping: ImportMapping, raw: dict[str, RawStream], *, input_path: str, extra: dict | None = None,
              t_origin: float | None = None) -> FlightLog:
    """Scale, rotate, align and resample raw streams into a one-episode ``FlightLog``.

    The grid is uniform over the IMU's span at ``mapping.rate_hz`` (default: the IMU's
    own rate, ``imu_rate``).  Optional streams that start late / end early are
    NaN-filled and masked (``/valid/...``) and reported in ``generator_json``
    ``streams.lost``.  ``t_origin`` (source clock, s): when given, output times are
    seconds since it (the log start) and it is kept as ``time_origin_s``."""
    conv: dict[str, tuple[np.ndarray, np.ndarray, str]] = {}
    ref_ok: dict[str, np.ndarray] = {}    # reference stream -> (N, k) validity of its source samples
    notes: dict[str, Any] = {}
    for name, sm in mapping.streams.items():
        if name not in raw:          # an optional stream absent from the log
            notes[name] = f"not in the log ({sm.topic or ', '.join(sm.fields)}); optional, skipped"
            continue
        rs = raw[name]
        t, v = np.asarray(rs.t, dtype=np.float64), np.asarray(rs.values, dtype=np.float64)
        if t_origin is not None:
            t = t - t_origin
        if t.ndim != 1 or len(t) < 2:
            raise LogImportError(f"{rs.label}: {len(t)} sample(s); at least 2 are needed for stream {name!r}")
        if not np.isfinite(t).all():
            raise LogImportError(f"{rs.label}: non-finite time stamps")
        dt = np.diff(t)
        if (dt < 0).any():
            k = int(np.argmax(dt < 0))
            raise LogImportError(f"{rs.label}: time stamps go backwards at sample {k + 1} "
                                 f"({float(t[k])!r} -> {float(t[k + 1])!r} s); the source is not time-ordered")
        if (dt == 0).any():
            k = int(np.argmax(dt == 0))
            raise LogImportError(f"{rs.label}: {int((dt == 0).sum())} duplicate time stamp(s), first at "
                                 f"{float(t[k])!r} s; this importer does not guess which sample to keep")
        bad = ~np.isfinite(v)
        if name in REFERENCE_STREAMS:
            # a reference may have dropouts: non-finite values and samples its flags mark
            # invalid are masked (never interpolated into), not an error
            okr = ~bad
            if rs.valid is not None:
                fl = np.asarray(rs.valid, bool)
                okr &= fl if fl.shape == v.shape else fl[:, :1]
            if name == "reference_attitude":
                okr = np.broadcast_to(okr.all(axis=1, keepdims=True), v.shape).copy()
                v = np.where(okr, v, np.array([1.0, 0.0, 0.0, 0.0]) if sm.order == "wxyz" else
                             np.array([0.0, 0.0, 0.0, 1.0]))
            v = np.where(okr, v, 0.0) if name != "reference_attitude" else v
            bad = np.zeros_like(bad)
        if bad.any():
            r, c = (int(x) for x in np.argwhere(bad)[0])
            raise LogImportError(f"{rs.label}: field {sm.fields[c]!r} has {int(bad.sum())} non-finite value(s), "
                                 f"first at t = {float(t[r])!r} s")
        v = v * sm.scale - sm.offset
        if sm.axes is not None:
            v = v @ sm.axes.T
            if name in REFERENCE_STREAMS:
                okr = (okr.astype(float) @ np.abs(sm.axes).T) > 0.5
        if name in REFERENCE_STREAMS:
            ref_ok[name] = okr
        if name in ATTITUDE_STREAMS:
            q = v if sm.order == "wxyz" else geometry.quat_xyzw_to_wxyz(v)
            n = np.linalg.norm(q, axis=-1)
            if (np.abs(n - 1.0) > 1e-2).any():
                k = int(np.argmax(np.abs(n - 1.0) > 1e-2))
                raise LogImportError(f"{rs.label}: quaternion norm {float(n[k])!r} at t = {float(t[k])!r} s is not ~1 "
                                     f"(check fields/order)")
            v = convert_attitude(q / n[:, None], sm.world_axes, sm.body_axes)
        conv[name] = (t, v, sm.interp)
        notes[name] = {"source": rs.label, "n_samples": int(len(t)),
                       "median_rate_hz": float(1.0 / np.median(dt)), "max_gap_s": float(dt.max())}
    # The output span is the IMU's (accel and gyro, the required streams): a stream
    # that starts late or ends early never crops the log; its samples outside its own
    # span are NaN-filled (float) or held (integer) and masked in /valid/<stream>.
    imu = [conv[r][0] for r in REQUIRED_STREAMS]
    t0 = max(t[0] for t in imu)
    t1 = min(t[-1] for t in imu)
    ref_t = conv[mapping.reference][0] if mapping.reference in REQUIRED_STREAMS else conv["gyro"][0]
    if mapping.start_s is not None:
        t0 = max(t0, ref_t[0] + mapping.start_s)
    if mapping.end_s is not None:
        t1 = min(t1, ref_t[0] + mapping.end_s)
    if not t1 > t0:
        spans = {n: (float(conv[n][0][0]), float(conv[n][0][-1])) for n in REQUIRED_STREAMS}
        raise LogImportError(f"{input_path}: the IMU streams do not overlap in time: {spans}")
    rate = mapping.rate_hz
    if rate is None:
        rate = imu_rate(conv["gyro"][0])
        notes["rate"] = f"{rate:g} Hz, chosen from the IMU (gyro median interval); override with --rate"
    else:
        notes["rate"] = f"{rate:g} Hz, from the mapping / --rate"
    n = int(math.floor((t1 - t0) * rate + 1e-9)) + 1
    from cio_jax.io._integrity import check_grid_size  # before allocating (docs/cli.md, bounds)

    check_grid_size(n, sum(c[1].shape[-1] for c in conv.values()), rate, input_path)
    grid = t0 + np.arange(n) / rate
    if len(grid) < 2:
        raise LogImportError(f"{input_path}: fewer than 2 output samples in the IMU span [{t0}, {t1}] s")
    if mapping.max_gap_s is not None:
        for name, (t, v, how) in conv.items():
            if how not in ("linear", "nlerp") or name in REFERENCE_STREAMS:   # reference gaps: masked below
                continue
            inside = (t[1:] > t0) & (t[:-1] < t1)
            gaps = np.diff(t) * inside
            if (gaps > mapping.max_gap_s).any():
                k = int(np.argmax(gaps))
                raise LogImportError(f"{raw[name].label}: gap of {gaps[k]:.3f} s at t = {float(t[k])!r} s exceeds "
                                     f"max_gap_s = {mapping.max_gap_s} (interpolating across it would invent data)")
    out: dict[str, np.ndarray] = {}
    valid: dict[str, np.ndarray] = {}
    lost = []
    for name, (t, v, how) in conv.items():
        out[name] = _interp(t, v, grid, how)
        if name in REQUIRED_STREAMS:
            continue
        if name in REFERENCE_STREAMS:
            out[name], valid[name] = _reference_on_grid(name, t, out[name], ref_ok[name], grid, how,
                                                        mapping.max_gap_s, notes, lost, raw[name].label)
            continue
        # Inside the stream's span, with half a sample interval of slack at either end
        # (a full one after the last sample of a held stream: its value stands until the next).
        # A held stream (often published on change, with a heartbeat) stands for up to its
        # longest observed interval after the last sample.
        h = float(np.median(np.diff(t)))
        tail = float(np.max(np.diff(t))) if how in ("previous", "nearest") else 0.5 * h
        ok = (grid >= t[0] - 0.5 * h) & (grid <= t[-1] + tail)
        if not ok.all():
            late, early = float(max(t[0] - t0, 0.0)), float(max(t1 - t[-1], 0.0))
            sm = mapping.streams[name]
            msg = (f"{raw[name].label} (stream {name}) covers {100 * ok.mean():.1f} % of the IMU span: "
                   f"starts {late:.3f} s late, ends {early:.3f} s early")
            if sm.required:
                raise LogImportError(f"{msg}; the mapping marks it required")
            notes[name]["coverage"] = float(ok.mean())
            notes[name]["missing_start_s"], notes[name]["missing_end_s"] = late, early
            fill = "held" if name == "encoder" else "0" if name == "mode" else "NaN"
            lost.append(msg + f" (outside it: {fill}, masked in /valid/{VALID_NAME[name]})")
            valid[name] = ok
    notes["lost"] = lost
    E = lambda x: x[None]  # one episode
    kw: dict[str, Any] = dict(time=E(grid), accel=E(out["accel"]), gyro=E(out["gyro"]))
    def nan_fill(name, x):
        if name in valid:
            x = np.where(valid[name][:, None], x, np.nan)
        return x

    if "attitude" in out:
        kw["attitude"] = E(nan_fill("attitude", out["attitude"] / np.linalg.norm(out["attitude"], axis=-1, keepdims=True)))
    for name in ("rotor_speed", "rotor_pwm"):
        if name in out:
            kw[name] = E(nan_fill(name, out[name]))
    rotor_masks = [valid[n] for n in ("rotor_speed", "rotor_pwm") if n in valid]
    if rotor_masks:
        kw["rotor_valid"] = E(np.logical_and.reduce(rotor_masks))
    if "attitude" in valid:
        kw["attitude_valid"] = E(valid["attitude"])
    if "encoder" in out:
        kw["encoder_counts"] = E(np.rint(out["encoder"]).astype(np.int64))   # held outside its span
        kw["counts_per_rev"] = mapping.streams["encoder"].counts_per_rev
        if "encoder" in valid:
            kw["encoder_valid"] = E(valid["encoder"])
    if "mode" in out:
        m = np.rint(out["mode"][:, 0])
        if not np.isin(m, (0, 1)).all():
            raise LogImportError(f"{raw['mode'].label}: mode values {np.unique(m)[:5].tolist()} are not 0/1 "
                                 "(0 = flying, 1 = rolling / on the ground)")
        if "mode" in valid:
            m = np.where(valid["mode"], m, 0)   # 0 outside the stream's span, masked in /valid/mode
            kw["mode_valid"] = E(valid["mode"])
        kw["mode"] = E(m.astype(np.int8))
    else:
        kw["mode"] = np.zeros((1, len(grid)), np.int8)
        notes["mode"] = (notes.get("mode", "not mapped") + ": 0 (flying) everywhere; `cio detect` infers "
                         "landed/flying from thrust and acceleration")
    refs = [n for n in REFERENCE_STREAMS if n in out]
    if refs:
        from cio_jax.io._schema import Reference

        sm0 = mapping.streams[refs[0]]
        rkw: dict[str, Any] = {}
        for n in refs:
            sm = mapping.streams[n]
            attr = {"reference_position": "position", "reference_attitude": "quat",
                    "reference_velocity": "velocity" if sm.frame == "world" else "velocity_body"}[n]
            m = valid[n]
            x = np.where(m, out[n], np.nan)
            if n == "reference_attitude":
                m = m.all(axis=-1)
                x = np.where(m[:, None], out[n] / np.linalg.norm(out[n], axis=-1, keepdims=True), np.nan)
            rkw[attr] = E(x)
            rkw[{"position": "position_valid", "quat": "quat_valid"}.get(attr, "velocity_valid")] = E(m)
        label = sm0.label or raw[refs[0]].label
        kw["reference"] = Reference(source=sm0.source, label=label, **rkw)
        notes["reference"] = (f"{kw['reference'].describe()}: " + "; ".join(
            f"{n.removeprefix('reference_')}"
            + (f" ({mapping.streams[n].frame} frame)" if n == "reference_velocity" else "")
            + " valid " + ", ".join(f"{a} {100 * valid[n][:, i].mean():.1f} %" for i, a in
                                    enumerate("wxyz" if n == "reference_attitude" else "xyz"))
            for n in refs if n != "reference_attitude")
            + ("; attitude valid %.1f %%" % (100 * valid["reference_attitude"].all(-1).mean())
               if "reference_attitude" in refs else ""))
    gen = {"importer": mapping.format, "input": str(input_path), "mapping_file": mapping.origin,
           "mapping": mapping.raw, "streams": notes, **(extra or {})}
    if t_origin is not None:
        gen["time_origin_s"] = float(t_origin)
        gen["time"] = "seconds since the log start; time_origin_s is the log start on the source clock (boot time)"
    log = FlightLog(**kw, vehicle_toml=mapping.vehicle_toml, generator_json=json.dumps(gen, default=str),
                    source=mapping.source)
    return validate(log)
