"""One entry point for every importer: the mapping resolved (a built-in name or a
file, the vehicle and the output rate overridden), the source imported, and the
summary of what was imported (what ``cio import`` prints)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.io._blackbox import import_blackbox
from cio_jax.io._csv import import_csv
from cio_jax.io._mapping import ImportMapping, builtin_mapping, load_mapping
from cio_jax.io._rosbag import import_rosbag
from cio_jax.io._schema import FlightLog
from cio_jax.io._ulog import import_ulog
from cio_jax.model import load, loads

# format -> the built-in mapping it uses by default (data/mappings/NAME.toml)
DEFAULT_MAPPINGS = {"ulog": "px4_ulog", "rosbag": "ros_imu", "csv": "flight_csv", "blackbox": "betaflight_blackbox"}


def import_mapping(format: str, mapping: str | Path | None = None, *, vehicle: str | Path | None = None,
                   rate_hz: float | None = None) -> ImportMapping:
    """The mapping an import follows, with the caller's overrides.

    Args:
        format: "ulog", "rosbag", "csv" or "blackbox".
        mapping: a mapping TOML file, or the name of a built-in mapping; None for the
            format's default (``DEFAULT_MAPPINGS``).
        vehicle: a vehicle TOML file, a built-in name, or "builtin" (the Rollocopter)
            to store with the log instead of the mapping's ``vehicle``.
        rate_hz: the uniform output rate instead of the mapping's ``rate_hz``.

    Returns:
        The parsed ``ImportMapping``.

    Raises:
        ConfigError: no such mapping file (field ``mapping``), an invalid mapping, or a
            vehicle whose rotor count differs from the mapping's PWM outputs (field
            ``vehicle``).
    """
    m = str(mapping if mapping is not None else DEFAULT_MAPPINGS[format])
    path = Path(m)
    if not path.is_file():
        if "/" in m or m.endswith(".toml"):
            raise ConfigError(f"no such file {m!r}", field="mapping")
        path = builtin_mapping(m)
    mp = load_mapping(path, format=format)
    if vehicle:
        mp = dataclasses.replace(mp, vehicle_toml=load(None if vehicle == "builtin" else vehicle).to_toml())
    if mp.vehicle_toml and mp.streams.get("rotor_pwm") is not None:
        n_map, n_veh = len(mp.streams["rotor_pwm"].fields), loads(mp.vehicle_toml).n_rotors
        if n_map != n_veh:
            raise ConfigError(f"the vehicle has {n_veh} rotors but the mapping reads {n_map} PWM outputs "
                              f"(streams.rotor_pwm.fields); give a mapping with {n_veh} outputs", field="vehicle")
    if rate_hz is not None:
        mp = dataclasses.replace(mp, rate_hz=float(rate_hz))
    return mp


def import_log(format: str, path: str | Path, mapping: ImportMapping, *, log_index: int = 1) -> FlightLog:
    """Import a source log with the importer of its format.

    Args:
        format: "ulog", "rosbag", "csv" or "blackbox".
        path: the source log.
        mapping: the mapping to follow (``import_mapping``).
        log_index: which log inside a blackbox file (1-based; other formats ignore it).

    Returns:
        The one-episode ``FlightLog``.
    """
    if format == "blackbox":
        return import_blackbox(path, mapping, log_index=log_index)
    fn = {"ulog": import_ulog, "rosbag": import_rosbag, "csv": import_csv}[format]
    return fn(path, mapping)


def import_summary(log: FlightLog, out: str | Path) -> dict:
    """What an imported log holds, as ``cio import --json`` prints it.

    Args:
        log: the imported log.
        out: where it was written.

    Returns:
        A dict: ``out``, ``source``, ``samples``, ``duration_s``, ``rate_hz``, the
        optional ``fields`` present, ``vehicle`` (its name or "unknown"), the importer's
        ``streams`` notes, ``time_origin_s``, ``lost`` (the streams that do not cover
        the IMU span) and, for a blackbox log, ``frames`` and ``flight_modes``.
    """
    dt = np.diff(log.time[0])
    summary = {
        "out": str(out), "source": log.source, "samples": log.n_steps,
        "duration_s": float(log.time[0, -1] - log.time[0, 0]), "rate_hz": float(1.0 / np.median(dt)),
        "fields": [f for f in ("attitude", "encoder_counts", "rotor_speed", "rotor_pwm")
                   if getattr(log, f) is not None] + ([f"reference ({log.reference.describe()})"]
                                                      if log.reference is not None else []),
        "vehicle": "unknown" if not log.vehicle_toml else log.vehicle().name,
        "streams": json.loads(log.generator_json)["streams"],
        "time_origin_s": json.loads(log.generator_json).get("time_origin_s"),
    }
    summary["lost"] = summary["streams"].get("lost", [])
    gen = json.loads(log.generator_json)
    if "frames" in gen:
        summary["frames"] = gen["frames"]
        summary["flight_modes"] = gen.get("flight_modes")
    return summary
