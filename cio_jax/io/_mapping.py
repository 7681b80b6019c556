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
``rotor_pwm``, ``encoder``, ``mode``.  Attitude takes ``world_axes``/``body_axes``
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
from cio_jax.errors import CioError, ConfigError
from cio_jax.io._schema import FlightLog, validate


class LogImportError(CioError):
    """A source log cannot be imported (names the topic, field or column)."""


FORMATS = ("ulog", "rosbag", "csv")

# stream name -> (number of components or None = any, default interp, schema units, FlightLog attr)
STREAMS: dict[str, tuple[int | None, str, str, str]] = {
    "accel": (3, "linear", "m/s^2", "accel"),
    "gyro": (3, "linear", "rad/s", "gyro"),
    "attitude": (4, "nlerp", "1", "attitude"),
    "rotor_speed": (None, "linear", "rev/s", "rotor_speed"),
    "rotor_pwm": (None, "previous", "us", "rotor_pwm"),
    "encoder": (2, "previous", "count", "encoder_counts"),
    "mode": (1, "previous", "1", "mode"),
}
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
}

_AXES = {"x": 0, "y": 1, "z": 2}
_STREAM_KEYS = {"topic", "fields", "time", "time_scale", "scale", "units", "axes", "interp",
                "world_axes", "body_axes", "order", "counts_per_rev", "offset"}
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
    if fmt != "csv" and (not isinstance(topic, str) or not topic):
        raise ConfigError(f"{key}.topic: expected the {'ULog message' if fmt == 'ulog' else 'bag topic'} name")
    fields = d.get("fields")
    if not isinstance(fields, list) or not fields or not all(isinstance(f, str) and f for f in fields):
        raise ConfigError(f"{key}.fields: expected a list of field/column names, got {fields!r}")
    if n is not None and len(fields) != n:
        raise ConfigError(f"{key}.fields: expected {n} names for {name}, got {len(fields)}")
    k = len(fields)
    default_time = {"ulog": "timestamp", "rosbag": "header", "csv": None}[fmt]
    time = d.get("time", default_time)
    if fmt == "csv" and time is None:
        time = None  # from the [csv] table
    if time is not None and not isinstance(time, str):
        raise ConfigError(f"{key}.time: expected a string, got {time!r}")
    if fmt == "rosbag" and time not in ("header", "bag"):
        raise ConfigError(f"{key}.time: expected 'header' (header.stamp) or 'bag' (receive time), got {time!r}")
    time_scale = _number(f"{key}.time_scale", d.get("time_scale", {"ulog": 1e-6, "rosbag": 1.0, "csv": 1.0}[fmt]),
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
        if k != 3 or name == "attitude":
            raise ConfigError(f"{key}.axes: only for 3-vector streams (accel, gyro); "
                              "attitude takes world_axes and body_axes")
        axes = _axis_matrix(f"{key}.axes", d["axes"])
    wa = ba = None
    order = "wxyz"
    if name == "attitude":
        wa = _axis_matrix(f"{key}.world_axes", d["world_axes"]) if "world_axes" in d else np.eye(3)
        ba = _axis_matrix(f"{key}.body_axes", d["body_axes"]) if "body_axes" in d else np.eye(3)
        order = d.get("order", "wxyz")
        if order not in ("wxyz", "xyzw"):
            raise ConfigError(f"{key}.order: expected 'wxyz' or 'xyzw', got {order!r}")
    else:
        for bad in ("world_axes", "body_axes", "order"):
            if bad in d:
                raise ConfigError(f"{key}.{bad}: only for the attitude stream")
    interp = d.get("interp", interp_default)
    if interp not in INTERPS:
        raise ConfigError(f"{key}.interp: expected one of {INTERPS}, got {interp!r}")
    if name in ("encoder", "mode") and interp in ("linear", "nlerp"):
        raise ConfigError(f"{key}.interp: {name} is integer-valued; use 'previous' or 'nearest'")
    return StreamMap(name, topic, tuple(fields), time, time_scale, scale, offset, axes, interp, wa, ba, order,
                     counts_per_rev)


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

        if vehicle == "builtin":
            vehicle_toml = load(None).to_toml()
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
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--mapping: no such file {str(p)!r}")
    try:
        data = tomllib.loads(p.read_text())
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


def build_log(mapping: ImportMapping, raw: dict[str, RawStream], *, input_path: str, extra: dict | None = None) -> FlightLog:
    """Scale, rotate, align and resample raw streams into a one-episode ``FlightLog``."""
    conv: dict[str, tuple[np.ndarray, np.ndarray, str]] = {}
    notes: dict[str, Any] = {}
    for name, sm in mapping.streams.items():
        rs = raw[name]
        t, v = np.asarray(rs.t, dtype=np.float64), np.asarray(rs.values, dtype=np.float64)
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
        if bad.any():
            r, c = (int(x) for x in np.argwhere(bad)[0])
            raise LogImportError(f"{rs.label}: field {sm.fields[c]!r} has {int(bad.sum())} non-finite value(s), "
                                 f"first at t = {float(t[r])!r} s")
        v = v * sm.scale - sm.offset
        if sm.axes is not None:
            v = v @ sm.axes.T
        if name == "attitude":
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
    # the common time span
    t0 = max(c[0][0] for c in conv.values())
    t1 = min(c[0][-1] for c in conv.values())
    if mapping.start_s is not None:
        t0 = max(t0, conv[mapping.reference][0][0] + mapping.start_s)
    if mapping.end_s is not None:
        t1 = min(t1, conv[mapping.reference][0][0] + mapping.end_s)
    if not t1 > t0:
        spans = {n: (float(c[0][0]), float(c[0][-1])) for n, c in conv.items()}
        raise LogImportError(f"{input_path}: the streams do not overlap in time: {spans}")
    if mapping.rate_hz is not None:
        n = int(math.floor((t1 - t0) * mapping.rate_hz + 1e-9)) + 1
        grid = t0 + np.arange(n) / mapping.rate_hz
    else:
        tr = conv[mapping.reference][0]
        grid = tr[(tr >= t0) & (tr <= t1)]
    if len(grid) < 2:
        raise LogImportError(f"{input_path}: fewer than 2 output samples in the common span [{t0}, {t1}] s")
    if mapping.max_gap_s is not None:
        for name, (t, v, how) in conv.items():
            if how not in ("linear", "nlerp"):
                continue
            inside = (t[1:] > t0) & (t[:-1] < t1)
            gaps = np.diff(t) * inside
            if (gaps > mapping.max_gap_s).any():
                k = int(np.argmax(gaps))
                raise LogImportError(f"{raw[name].label}: gap of {gaps[k]:.3f} s at t = {float(t[k])!r} s exceeds "
                                     f"max_gap_s = {mapping.max_gap_s} (interpolating across it would invent data)")
    out: dict[str, np.ndarray] = {}
    for name, (t, v, how) in conv.items():
        out[name] = _interp(t, v, grid, how)
    E = lambda x: x[None]  # one episode
    kw: dict[str, Any] = dict(time=E(grid), accel=E(out["accel"]), gyro=E(out["gyro"]))
    if "attitude" in out:
        kw["attitude"] = E(out["attitude"] / np.linalg.norm(out["attitude"], axis=-1, keepdims=True))
    for name in ("rotor_speed", "rotor_pwm"):
        if name in out:
            kw[name] = E(out[name])
    if "encoder" in out:
        kw["encoder_counts"] = E(np.rint(out["encoder"]).astype(np.int64))
        kw["counts_per_rev"] = mapping.streams["encoder"].counts_per_rev
    if "mode" in out:
        m = np.rint(out["mode"][:, 0])
        if not np.isin(m, (0, 1)).all():
            raise LogImportError(f"{raw['mode'].label}: mode values {np.unique(m)[:5].tolist()} are not 0/1 "
                                 "(0 = flying, 1 = rolling / on the ground)")
        kw["mode"] = E(m.astype(np.int8))
    else:
        kw["mode"] = np.zeros((1, len(grid)), np.int8)
        notes["mode"] = "not mapped: 0 (flying) everywhere"
    gen = {"importer": mapping.format, "input": str(input_path), "mapping_file": mapping.origin,
           "mapping": mapping.raw, "streams": notes, **(extra or {})}
    log = FlightLog(**kw, vehicle_toml=mapping.vehicle_toml, generator_json=json.dumps(gen, default=str),
                    source=mapping.source)
    return validate(log)
