"""ROS 1 (.bag) and ROS 2 (directory or .mcap/.db3) bag importer (rosbags' AnyReader).

``fields`` are attribute paths into the message, with indices: for
``sensor_msgs/Imu`` ``linear_acceleration.x``, ``angular_velocity.z``,
``orientation.w``; for ``sensor_msgs/JointState`` ``position[0]``, ``velocity[1]``;
for ``std_msgs/Float64MultiArray`` ``data[3]``.  ``time = "header"`` uses
``header.stamp``; ``"bag"`` the bag's receive time.  REP 103: ROS body frames are
already FLU and world frames ENU, so IMU axes usually map one to one.

Reference streams (``reference_position``, ``reference_velocity``,
``reference_attitude``) may name validity flags in the same message (``valid``, one
attribute path for every component or one per field, as for ULog and CSV): a sample
whose flag reads 0 (False) is invalid and masked in ``/reference/*_valid``, like a
non-finite value.  PX4's ROS 2 topics carry them (``px4_msgs/VehicleLocalPosition``:
``xy_valid``, ``z_valid``, ``v_xy_valid``, ``v_z_valid``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cio_jax.errors import LogImportError
from cio_jax.io._mapping import ImportMapping
from cio_jax.io._resample import RawStream, build_log
from cio_jax.io._sniff import open_source

_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def _compile_path(path: str, label: str):
    parts = []
    for seg in path.split("."):
        m = _PART.match(seg)
        if not m:
            raise LogImportError(f"{label}: field {path!r}: cannot parse {seg!r} (expected name or name[i])")
        parts.append((m.group(1), [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]))
    return parts


def _get(msg, parts, path: str, label: str):
    x = msg
    for name, idx in parts:
        if not hasattr(x, name):
            fields = [f for f in dir(x) if not f.startswith("_")]
            raise LogImportError(f"{label}: message {type(x).__name__} has no field {name!r} (in {path!r}); "
                                 f"fields: {fields}")
        x = getattr(x, name)
        for i in idx:
            try:
                x = x[i]
            except (IndexError, TypeError):
                raise LogImportError(f"{label}: field {path!r}: index {i} out of range") from None
    try:
        return float(x)
    except (TypeError, ValueError):
        raise LogImportError(f"{label}: field {path!r} is not a number ({type(x).__name__})") from None


def import_rosbag(path: str | Path, mapping: ImportMapping | str | Path):
    """Read a ROS 1 bag or a ROS 2 bag into a one-episode ``FlightLog`` following ``mapping``.

    Args:
        path: the source log.
        mapping: an ``ImportMapping`` or the path of a mapping TOML (docs/sysid.md).

    Returns:
        The validated one-episode ``FlightLog`` (times in seconds).

    Raises:
        ConfigError: an invalid mapping (names the key).
        LogImportError: the source is not a ROS bag, or a mapped topic or field is missing or
            cannot be resampled (names it).
        FileNotFoundError: no such source.
    """
    from rosbags.highlevel import AnyReader

    p, mapping = open_source(path, mapping, "rosbag")
    by_topic: dict[str, list] = {}
    for name, sm in mapping.streams.items():
        by_topic.setdefault(sm.topic, []).append((name, sm, _compile_path_all(sm, f"topic {sm.topic!r}"),
                                                  [_compile_path(f, f"topic {sm.topic!r}") for f in sm.valid]))
    data = {name: ([], [], []) for name in mapping.streams}
    try:
        reader = AnyReader([p])
        reader.open()
    except Exception as e:  # rosbags raises its own reader errors for bad files
        raise LogImportError(f"{p}: not a readable ROS 1/ROS 2 bag ({type(e).__name__}: {e})") from None
    try:
        topics = {c.topic: c for c in reader.connections}
        for topic in by_topic:
            if topic not in topics:
                raise LogImportError(f"{p}: topic {topic!r} not in the bag; topics: {sorted(topics)}")
        conns = [c for c in reader.connections if c.topic in by_topic]
        for conn, stamp, rawdata in reader.messages(connections=conns):
            msg = reader.deserialize(rawdata, conn.msgtype)
            for name, sm, parts, vparts in by_topic[conn.topic]:
                label = f"topic {conn.topic!r} ({conn.msgtype})"
                if sm.time == "header":
                    h = getattr(msg, "header", None)
                    if h is None:
                        raise LogImportError(f"{label}: message has no header (stream {name}); "
                                             "use time = \"bag\"")
                    t = h.stamp.sec + 1e-9 * h.stamp.nanosec
                else:
                    t = stamp * 1e-9
                data[name][0].append(t * sm.time_scale)
                data[name][1].append([_get(msg, pp, f, label) for pp, f in zip(parts, sm.fields)])
                if vparts:
                    data[name][2].append([_get(msg, pp, f, f"{label}, stream {name}.valid")
                                          for pp, f in zip(vparts, sm.valid)])
    finally:
        reader.close()
    raw = {}
    for name, (t, v, fl) in data.items():
        sm = mapping.streams[name]
        label = f"topic {sm.topic!r}"
        if not t:
            raise LogImportError(f"{p}: {label} has no messages (stream {name})")
        t = np.asarray(t)
        v = np.asarray(v, dtype=np.float64)
        order = np.argsort(t, kind="stable")  # bag order is receive order; header stamps may interleave
        flags = np.asarray(fl, dtype=np.float64)[order] != 0 if sm.valid else None
        raw[name] = RawStream(name, label, t[order], v[order], flags)
    return build_log(mapping, raw, input_path=str(p))


def _compile_path_all(sm, label):
    return [_compile_path(f, label) for f in sm.fields]
