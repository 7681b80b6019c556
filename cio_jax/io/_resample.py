"""Resampling raw source streams onto the output grid: the second half of every
importer (ULog, blackbox, ROS bag, CSV).  ``build_log`` scales, rotates, aligns and
resamples the streams a reader collected (``RawStream``) into a one-episode
``FlightLog`` following an ``ImportMapping`` (docs/sysid.md)."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np

from cio_jax import geometry
from cio_jax.errors import LogImportError
from cio_jax.io._integrity import check_grid_size
from cio_jax.io._mapping import ATTITUDE_STREAMS, REFERENCE_STREAMS, REQUIRED_STREAMS, ImportMapping
from cio_jax.io._schema import FlightLog, Reference
from cio_jax.io._validate import validate


@dataclasses.dataclass
class RawStream:
    """Samples of one stream as read from the source: t (N,) [s], values (N, k) raw units."""

    name: str
    label: str          # "topic 'x'" / "column 'y'" for messages
    t: np.ndarray
    values: np.ndarray
    valid: np.ndarray | None = None   # (N, k) bool, reference streams' validity flags (True = valid)


def convert_attitude(q: np.ndarray, world_axes: np.ndarray, body_axes: np.ndarray) -> np.ndarray:
    """Re-express world-from-body quaternions in our frames: R_out = W R_in B^T.

    Args:
        q: (N, 4) unit quaternions (w, x, y, z), world-from-body in the source frames.
        world_axes: (3, 3) axis map of the source world frame, v_out = W v_in.
        body_axes: (3, 3) axis map of the source body frame.

    Returns:
        (N, 4) quaternions with a continuous sign (no flips between samples).
    """
    R = world_axes @ geometry.quat_to_rot(q) @ body_axes.T
    out = geometry.rot_to_quat(R)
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
    """The output rate chosen from IMU stamps.

    Args:
        t: (N,) IMU sample times [s].

    Returns:
        1 / median interval [Hz], rounded to a whole number of Hz (to 0.1 Hz below 10 Hz).
    """
    r = 1.0 / float(np.median(np.diff(t)))
    return float(round(r)) if r >= 10 else round(r, 1)



def build_log(mapping: ImportMapping, raw: dict[str, RawStream], *, input_path: str, extra: dict | None = None,
              t_origin: float | None = None) -> FlightLog:
    """Scale, rotate, align and resample raw streams into a one-episode ``FlightLog``.

    The grid is uniform over the IMU's span at ``mapping.rate_hz`` (default: the IMU's
    own rate, ``imu_rate``).  Optional streams that start late / end early are
    NaN-filled and masked (``/valid/...``) and reported in ``generator_json``
    ``streams.lost``.

    Args:
        mapping: the parsed import mapping.
        raw: the streams the reader collected, by stream name (an optional stream
            absent from the source is missing here).
        input_path: the source file, named in errors and stored in ``generator_json``.
        extra: more entries for ``generator_json`` (the reader's notes).
        t_origin: the log start on the source clock [s]; when given, output times are
            seconds since it and it is kept as ``time_origin_s``.

    Returns:
        The validated one-episode log.

    Raises:
        LogImportError: a stream that cannot be resampled (too few samples, time going
            backwards, duplicate stamps, non-finite values, gaps, no IMU overlap).
    """
    notes: dict[str, Any] = {}
    conv, ref_ok = _convert_streams(mapping, raw, notes, t_origin)
    grid, t0, t1 = _output_grid(mapping, conv, notes, input_path)
    _check_gaps(mapping, conv, raw, t0, t1)
    out, valid, lost = _on_grid(mapping, conv, raw, ref_ok, grid, t0, t1, notes)
    notes["lost"] = lost
    kw = _log_fields(mapping, raw, out, valid, grid, notes)
    gen = {"importer": mapping.format, "input": str(input_path), "mapping_file": mapping.origin,
           "mapping": mapping.raw, "streams": notes, **(extra or {})}
    if t_origin is not None:
        gen["time_origin_s"] = float(t_origin)
        gen["time"] = "seconds since the log start; time_origin_s is the log start on the source clock (boot time)"
    log = FlightLog(**kw, vehicle_toml=mapping.vehicle_toml, generator_json=json.dumps(gen, default=str),
                    source=mapping.source)
    return validate(log)


def _convert_streams(mapping: ImportMapping, raw: dict[str, RawStream], notes: dict, t_origin: float | None):
    """Each raw stream checked and converted to SI units and our frames: name -> (t, v,
    interp), and the (N, k) validity of each reference stream's source samples."""
    conv: dict[str, tuple[np.ndarray, np.ndarray, str]] = {}
    ref_ok: dict[str, np.ndarray] = {}    # reference stream -> (N, k) validity of its source samples
    for name, sm in mapping.streams.items():
        if name not in raw:          # an optional stream absent from the log
            notes[name] = f"not in the log ({sm.topic or ', '.join(sm.fields)}); optional, skipped"
            continue
        rs = raw[name]
        t, v = np.asarray(rs.t, dtype=np.float64), np.asarray(rs.values, dtype=np.float64)
        if t_origin is not None:
            t = t - t_origin
        dt = _check_stamps(rs, name, t)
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
    return conv, ref_ok


def _check_stamps(rs: RawStream, name: str, t: np.ndarray) -> np.ndarray:
    """``LogImportError`` unless a stream's stamps are finite and strictly increasing;
    returns their intervals."""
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
    return dt


def _output_grid(mapping: ImportMapping, conv: dict, notes: dict, input_path: str):
    """The uniform output grid over the IMU's span (and the span [t0, t1])."""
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
        notes["rate"] = f"{rate:g} Hz, chosen from the IMU (gyro median interval); override with rate_hz"
    else:
        notes["rate"] = f"{rate:g} Hz, from the mapping / rate_hz"
    n = int(math.floor((t1 - t0) * rate + 1e-9)) + 1
    check_grid_size(n, sum(c[1].shape[-1] for c in conv.values()), rate, input_path)  # before allocating
    grid = t0 + np.arange(n) / rate
    if len(grid) < 2:
        raise LogImportError(f"{input_path}: fewer than 2 output samples in the IMU span [{t0}, {t1}] s")
    return grid, t0, t1


def _check_gaps(mapping: ImportMapping, conv: dict, raw: dict, t0: float, t1: float) -> None:
    """Refuse a gap longer than ``max_gap_s`` in a linearly interpolated stream."""
    if mapping.max_gap_s is None:
        return
    for name, (t, v, how) in conv.items():
        if how not in ("linear", "nlerp") or name in REFERENCE_STREAMS:   # reference gaps: masked below
            continue
        inside = (t[1:] > t0) & (t[:-1] < t1)
        gaps = np.diff(t) * inside
        if (gaps > mapping.max_gap_s).any():
            k = int(np.argmax(gaps))
            raise LogImportError(f"{raw[name].label}: gap of {gaps[k]:.3f} s at t = {float(t[k])!r} s exceeds "
                                 f"max_gap_s = {mapping.max_gap_s} (interpolating across it would invent data)")


def _on_grid(mapping: ImportMapping, conv: dict, raw: dict, ref_ok: dict, grid: np.ndarray, t0: float, t1: float,
             notes: dict):
    """Every stream interpolated onto the grid, the validity of the partial ones, and
    the report lines of the streams that do not cover the IMU span."""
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
    return out, valid, lost


def _log_fields(mapping: ImportMapping, raw: dict, out: dict, valid: dict, grid: np.ndarray, notes: dict) -> dict:
    """The ``FlightLog`` fields (one episode) from the streams on the grid."""
    E = lambda x: x[None]  # one episode  # noqa: E731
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
        kw["reference"] = _reference(mapping, raw, out, valid, refs, notes)
    return kw


def _reference(mapping: ImportMapping, raw: dict, out: dict, valid: dict, refs: list, notes: dict) -> Reference:
    """The ``/reference`` group from the reference streams on the grid."""
    E = lambda x: x[None]  # one episode  # noqa: E731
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
    ref = Reference(source=sm0.source, label=label, **rkw)
    notes["reference"] = (f"{ref.describe()}: " + "; ".join(
        f"{n.removeprefix('reference_')}"
        + (f" ({mapping.streams[n].frame} frame)" if n == "reference_velocity" else "")
        + " valid " + ", ".join(f"{a} {100 * valid[n][:, i].mean():.1f} %" for i, a in
                                enumerate("wxyz" if n == "reference_attitude" else "xyz"))
        for n in refs if n != "reference_attitude")
        + ("; attitude valid %.1f %%" % (100 * valid["reference_attitude"].all(-1).mean())
           if "reference_attitude" in refs else ""))
    return ref
