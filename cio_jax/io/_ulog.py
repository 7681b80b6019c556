"""PX4 ULog importer (pyulog).

PX4 conventions and how they map onto ours (docs/architecture.md, "Frames and units"):

- body frame FRD (x forward, y right, z down) -> ours FLU: (x, y, z) -> (x, -y, -z);
- world frame NED -> ours ENU-like (x, y horizontal, z up): (n, e, d) -> (e, n, -d);
- ``vehicle_attitude.q`` is (w, x, y, z), NED-from-FRD; ours is ENU-from-FLU:
  R_ours = W R_px4 B^T with W the NED->ENU and B the FRD->FLU axis maps
  (mapping keys ``world_axes = ["y", "x", "-z"]``, ``body_axes = ["x", "-y", "-z"]``);
- ``sensor_combined.accelerometer_m_s2`` is specific force (reads -9.81 on z at rest
  in FRD, hence +9.81 in FLU, as our schema wants); timestamps in microseconds.
- ``actuator_outputs.output[i]`` are PWM [us] on PX4's PWM outputs.

A topic name ``"actuator_outputs:1"`` selects multi-instance ``multi_id`` 1.

Time: output times are seconds since the log start (``ULog.start_timestamp``); the
start on PX4's boot clock is kept as ``generator_json["time_origin_s"]``.  The grid
is the IMU's span at the IMU's rate (or ``rate_hz``/``--rate``); a topic that starts
late or ends early is NaN-filled and masked (``/valid/...``), never a crop.

``actuator_outputs`` -> thrust: the values are PWM [us] (``rotor_pwm``); consumers turn
them into per-rotor thrust with the vehicle's ``[rotor.pwm]`` map,
T_i = a pwm^2 + b pwm + c for pwm_min <= pwm <= pwm_max (0 below pwm_min: PX4 writes
PWM_DISARMED, e.g. 900 us, when disarmed), and into an equivalent rotor speed
n_i = sqrt(T_i / C_T).  Output order is PX4's motor order for the airframe (the
vehicle config's rotor table must list rotors in that order).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cio_jax.errors import LogImportError
from cio_jax.io._mapping import ImportMapping
from cio_jax.io._resample import RawStream, build_log
from cio_jax.io._sniff import open_source


def _split(topic: str) -> tuple[str, int]:
    if ":" in topic:
        name, _, mid = topic.partition(":")
        try:
            return name, int(mid)
        except ValueError:
            raise LogImportError(f"topic {topic!r}: expected NAME or NAME:MULTI_ID") from None
    return topic, 0


def import_ulog(path: str | Path, mapping: ImportMapping | str | Path):
    """Read a PX4 ULog file into a one-episode ``FlightLog`` following ``mapping``.

    Args:
        path: the source log.
        mapping: an ``ImportMapping`` or the path of a mapping TOML (docs/sysid.md).

    Returns:
        The validated one-episode ``FlightLog`` (times in seconds since the log start).

    Raises:
        ConfigError: an invalid mapping (names the key).
        LogImportError: the source is not a ULog file, or a mapped topic or field is missing or
            cannot be resampled (names it).
        FileNotFoundError: no such source.
    """
    import pyulog
    from pyulog import ULog

    p, mapping = open_source(path, mapping, "ulog")
    names = sorted({_split(s.topic)[0] for s in mapping.streams.values()})
    try:
        ulog = ULog(str(p), names)
    except Exception as e:  # pyulog raises bare Exceptions on corrupt files
        raise LogImportError(f"{p}: not a readable ULog file ({type(e).__name__}: {e})") from None
    have = {(d.name, d.multi_id): d for d in ulog.data_list}
    raw = {}
    for name, sm in mapping.streams.items():
        topic, mid = _split(sm.topic)
        d = have.get((topic, mid))
        if d is None and sm.optional:
            continue
        if d is None:
            avail = sorted({f"{n}:{m}" if m else n for (n, m) in have}) or "none of the mapped topics"
            raise LogImportError(f"{p}: topic {sm.topic!r} (stream {name}) not in the log; "
                                 f"mapped topics present: {avail}")
        label = f"topic {sm.topic!r}"
        cols = []
        for f in sm.fields:
            if f not in d.data:
                raise LogImportError(f"{label}: no field {f!r} (stream {name}); fields: {sorted(d.data)}")
            cols.append(np.asarray(d.data[f], dtype=np.float64))
        if sm.time not in d.data:
            raise LogImportError(f"{label}: no time field {sm.time!r} (stream {name})")
        t = np.asarray(d.data[sm.time], dtype=np.float64) * sm.time_scale
        flags = None
        if sm.valid:
            for f in sm.valid:
                if f not in d.data:
                    raise LogImportError(f"{label}: no validity field {f!r} (stream {name}.valid); "
                                         f"fields: {sorted(d.data)}")
            flags = np.stack([np.asarray(d.data[f]) != 0 for f in sm.valid], axis=-1)
        raw[name] = RawStream(name, label, t, np.stack(cols, axis=-1), flags)
    extra = {"pyulog": pyulog.__version__ if hasattr(pyulog, "__version__") else "?",
             "sys_name": ulog.msg_info_dict.get("sys_name"), "ver_hw": ulog.msg_info_dict.get("ver_hw")}
    return build_log(mapping, raw, input_path=str(p), extra=extra, t_origin=ulog.start_timestamp * 1e-6)
