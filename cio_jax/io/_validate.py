"""Validation of a ``FlightLog`` against the schema: wrong dtype, shape, unit,
non-increasing time or a NaN/Inf is a ``SchemaError`` that names the HDF5 path of
the field.  Validation never fixes anything."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from cio_jax.errors import ConfigError, SchemaError
from cio_jax.io._fields import (
    B,
    FIELDS,
    MASKED,
    REFERENCE_FIELDS,
    REFERENCE_MASKED,
    REFERENCE_SOURCES,
    TRUTH_FIELDS,
    UNIT_NORM_TOL,
    Field,
)
from cio_jax.io._schema import FlightLog, Reference, Truth, get_field
from cio_jax.io._timing import check_plausible
from cio_jax.model import loads


def _shape_sym(shape: tuple, sizes: dict) -> tuple[str, tuple]:
    sym = "(" + ", ".join("n_rotors" if s == "R" else str(s) for s in shape) + ")"
    return sym, tuple(sizes.get(s, s) if isinstance(s, str) else s for s in shape)


def check_array(f: Field, x: Any, sizes: dict, valid: np.ndarray | None = None) -> None:
    """Check one field's type, dtype, shape and finiteness.

    Args:
        f: the schema field.
        x: the value.
        sizes: the sizes of the symbols "E", "T" and "R".
        valid: (E, T) mask; finiteness is required only where it is True.

    Raises:
        SchemaError: names the field and what was expected.
    """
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
    """Check a log against the schema (never fixes anything).

    Args:
        log: the log.

    Returns:
        ``log`` unchanged, so ``validate(make())`` chains.

    Raises:
        SchemaError: names the field (HDF5 path) and what was expected.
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
    check_plausible(log)  # values beyond any sensor's range (docs/cli.md)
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

