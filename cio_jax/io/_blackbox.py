"""Betaflight / Cleanflight blackbox importer (``.BBL``, ``.BFL``), via ``orangebox``.

What the log holds and how it maps (header names as Betaflight writes them):

- ``time`` [us] per main frame (I and P frames); output times are seconds since the
  first valid frame, whose time on the flight controller's clock is kept as
  ``generator_json["time_origin_s"]``;
- ``gyroADC[0..2]``: body rates in LSB with ``gyro_scale`` (an IEEE float stored as its
  bit pattern) deg/s per LSB (1.0 in Betaflight 3.1+: already deg/s);
- ``accSmooth[0..2]``: specific force, ``acc_1G`` LSB per g;
- ``motor[0..3]`` (or more): motor commands in the ESC protocol's units (DShot
  48..2047, or PWM us; ``motorOutput`` in the headers gives the range), imported as
  ``/rotor/pwm`` unscaled: the vehicle's ``[rotor.pwm]`` map must be in those units;
- ``flightModeFlags`` (slow frames): Betaflight 3.x writes its mode-box activation mask
  here (``rcModeActivationMask``: bit 0 ARM, bit 1 ANGLE, bit 2 HORIZON; neither ANGLE
  nor HORIZON = rate/acro), summarised in ``generator_json["flight_modes"]``.  Armed is
  not airborne and Betaflight has no land detector: ``/mode`` is not imported and
  ``cio detect`` infers on the ground / flying from thrust and acceleration.

Axes: the logged sensor frame is x forward, y left, z up (FLU, ours).  Evidence in
docs/real-logs.md: the accelerometer reads +1 g on z at rest, the rates follow the
stick commands with Betaflight's signs, and the integrated pitch/roll rates precede the
drag-induced specific force with the signs FLU predicts.

A file that ends mid-frame (a log cut by a crash or a full flash) imports up to the
last decodable frame, and says so (``frames.truncated``).  Frames before the first intra (I) frame (a log that starts mid-stream, or a file cut
at a flash page) cannot be decoded and are dropped, as are frames with a time that does
not increase; both are counted in the report.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np

from cio_jax.errors import LogImportError
from cio_jax.io._mapping import ImportMapping
from cio_jax.io._resample import RawStream, build_log
from cio_jax.io._sniff import open_source


def _float_bits(v) -> float:
    return struct.unpack("<f", struct.pack("<I", int(v) & 0xFFFFFFFF))[0]


def read_blackbox(path: str | Path, log_index: int = 1) -> tuple[dict, list[str], np.ndarray, dict]:
    """The main frames of one log in a blackbox file.

    Args:
        path: the blackbox file.
        log_index: which log inside the file (1-based).

    Returns:
        ``(headers, names, values, notes)``: the header fields, the main-frame field
        names, the values (N, F) as float with NaN for absent slow fields, and the
        decoding notes (frames, dropped frames, truncation).

    Raises:
        LogImportError: not a readable blackbox log, or no intra frame to decode.
    """
    from orangebox import Parser

    p = Path(path)
    try:
        parser = Parser.load(str(p), log_index)
    except Exception as e:  # orangebox raises bare exceptions on bad files
        raise LogImportError(f"{p}: not a readable blackbox log ({type(e).__name__}: {e})") from None
    names = list(parser.field_names)
    rows, kinds = [], []
    logging.getLogger("orangebox").setLevel(logging.ERROR)
    truncated = None
    it = parser.frames()
    while True:
        try:
            fr = next(it)
        except StopIteration:
            break
        except Exception as e:  # a file cut mid-frame (crash logs often are): keep what decoded
            truncated = f"decoding stopped after {len(rows)} frames ({type(e).__name__}: {e})"
            break
        rows.append(fr.data)
        kinds.append(fr.type.value)
    if "I" not in kinds:
        raise LogImportError(f"{p}: no intra (I) frame in log {log_index}; nothing can be decoded")
    first = kinds.index("I")
    F = len(names)
    vals = np.array([[x if isinstance(x, (int, float)) else np.nan for x in (r + ("",) * (F - len(r)))[:F]]
                     for r in rows[first:]], dtype=np.float64)
    notes = {"frames": len(rows), "dropped_before_first_I_frame": first, "truncated": truncated}
    return dict(parser.headers), names, vals, notes


def import_blackbox(path: str | Path, mapping: ImportMapping | str | Path | None = None, log_index: int = 1):
    """Read a Betaflight/Cleanflight blackbox log into a one-episode ``FlightLog``.

    Args:
        path: the source log.
        mapping: an ``ImportMapping``, the path of a mapping TOML (docs/sysid.md), or None: the built-in
            ``betaflight_blackbox`` mapping.
        log_index: which log inside the file (1-based).

    Returns:
        The validated one-episode ``FlightLog`` (times in seconds since the first valid frame).

    Raises:
        ConfigError: an invalid mapping (names the key).
        LogImportError: the source is not a blackbox log, or a mapped field is missing or
            cannot be resampled (names it).
        FileNotFoundError: no such source.
    """
    p, mapping = open_source(path, mapping, "blackbox", default_mapping="betaflight_blackbox")
    headers, names, vals, notes = read_blackbox(p, log_index)
    col = {n: i for i, n in enumerate(names)}
    if "time" not in col:
        raise LogImportError(f"{p}: no 'time' field in the main frames; fields: {names}")
    # header units
    try:
        acc_1g = float(headers["acc_1G"])
    except (KeyError, TypeError, ValueError):
        raise LogImportError(f"{p}: header 'acc_1G' missing or not a number (needed for accSmooth units)") from None
    gs = headers.get("gyro_scale")
    if gs is None:
        raise LogImportError(f"{p}: header 'gyro_scale' missing (needed for gyroADC units)")
    gyro_dps = _float_bits(gs) if isinstance(gs, int) and gs > 1000 else float(gs)
    fw = str(headers.get("Firmware type", "")) + " " + str(headers.get("Firmware revision", ""))
    if "inav" in fw.lower():
        raise LogImportError(f"{p}: INAV blackbox logs use other units and axes; this importer reads "
                             "Betaflight/Cleanflight logs")
    t_us = vals[:, col["time"]]
    good = np.isfinite(t_us)
    keep = np.zeros(len(t_us), bool)
    last = -np.inf
    for i in np.nonzero(good)[0]:            # strictly increasing time, first occurrence wins
        if t_us[i] > last:
            keep[i] = True
            last = t_us[i]
    notes["dropped_time_not_increasing"] = int(good.sum() - keep.sum())
    vals = vals[keep]
    t = vals[:, col["time"]] * 1e-6
    t_origin = float(t[0])
    pre = {"accel": 1.0 / acc_1g, "gyro": gyro_dps}          # -> g, deg/s; the mapping's units do the rest
    raw = {}
    for name, sm in mapping.streams.items():
        missing = [f for f in sm.fields if f not in col]
        if missing:
            if sm.optional:
                continue
            raise LogImportError(f"{p}: field {missing[0]!r} (stream {name}) not in the log; fields: {names}")
        v = vals[:, [col[f] for f in sm.fields]] * pre.get(name, 1.0)
        ok = np.isfinite(v).all(-1)
        raw[name] = RawStream(name, f"fields {list(sm.fields)}", t[ok], v[ok])
    modes = {}
    if "flightModeFlags" in col:
        f = vals[:, col["flightModeFlags"]]
        f = f[np.isfinite(f)].astype(np.int64)
        if len(f):
            modes = {"samples": int(len(f)), "armed": float(np.mean(f & 1 != 0)), "angle": float(np.mean(f & 2 != 0)),
                     "horizon": float(np.mean(f & 4 != 0)), "rate_acro": float(np.mean(f & 6 == 0)),
                     "raw_values": sorted({int(x) for x in f})[:16],
                     "decoding": "Betaflight 3.x mode-box mask: bit 0 ARM, 1 ANGLE, 2 HORIZON"}
    extra = {"firmware": fw.strip(), "craft_name": headers.get("Craft name"), "acc_1G": acc_1g,
             "gyro_deg_s_per_lsb": gyro_dps, "motor_output_range": headers.get("motorOutput"),
             "frames": notes, "flight_modes": modes, "log_index": log_index}
    return build_log(mapping, raw, input_path=str(p), extra=extra, t_origin=t_origin)
