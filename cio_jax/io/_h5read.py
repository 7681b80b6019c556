"""Reading the flight-log schema from HDF5 (h5py): ``read_log``, ``iter_log`` and
``log_info``.  The file's structure, attributes, dtypes and units are checked before
any array is read, and every selection is validated; a flipped byte fails the
dataset's Fletcher32 checksum (``SchemaError`` naming the field)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from cio_jax.errors import SchemaError
from cio_jax.io._fields import (
    ALL_FIELDS,
    BY_PATH,
    EXTRA_GROUP,
    FIELDS,
    GROUPS,
    REFERENCE_FIELDS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    TRUTH_FIELDS,
)
from cio_jax.io._schema import FlightLog, Reference, Truth
from cio_jax.io._sniff import IMPORTER, KIND_NAMES, sniff
from cio_jax.io._validate import validate


def _open(path: str | os.PathLike) -> h5py.File:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    try:
        return h5py.File(p, "r")
    except OSError as e:
        raise SchemaError(f"{p}: not a readable HDF5 file ({e}){_import_hint(p)}") from None


def _import_hint(p: Path) -> str:
    """For a file that is not HDF5: what it looks like and how to import it."""
    try:
        kind = sniff(p)
    except OSError:
        return ""
    how = IMPORTER.get(kind)
    if kind == "hdf5":
        return "; it has the HDF5 signature but does not open: damaged or truncated?"
    if how is None:
        return f"; it looks like {KIND_NAMES.get(kind, kind)}"
    if kind == "text" and p.suffix.lower() not in ("", ".csv", ".txt", ".tsv", ".dat", ".h5", ".hdf5"):
        return f"; it is a text file ({p.suffix}), not a flight log"
    extra = " (thrust-stand data: `cio sysid stand`)" if kind == "text" else ""
    return (f"; it looks like {KIND_NAMES[kind]}: flight logs are HDF5, import it first with "
            f"`{how} {p} --out log.h5`{extra} (docs/real-logs.md)")


def _attr_str(h: h5py.File, key: str, where: str) -> str:
    if key not in h.attrs:
        raise SchemaError(f"{where}/@{key}: missing root attribute")
    v = h.attrs[key]
    if isinstance(v, bytes):
        v = v.decode("utf-8")
    if not isinstance(v, str):
        raise SchemaError(f"{where}/@{key}: expected a string attribute, got {type(v).__name__}")
    return v


def _check_file(h: h5py.File, where: str) -> dict:
    """Structure, attributes, dtypes and units; returns the root metadata."""
    name = _attr_str(h, "schema", where)
    if name != SCHEMA_NAME:
        raise SchemaError(f"{where}/@schema: expected {SCHEMA_NAME!r}, got {name!r}")
    if "schema_version" not in h.attrs:
        raise SchemaError(f"{where}/@schema_version: missing root attribute")
    ver = h.attrs["schema_version"]
    if not np.issubdtype(np.asarray(ver).dtype, np.integer) or int(ver) != SCHEMA_VERSION:
        raise SchemaError(f"{where}/@schema_version: this reader reads version {SCHEMA_VERSION}, got {ver!r}")
    meta = {k: _attr_str(h, k, where) for k in ("vehicle_toml", "generator_json", "source")}
    # No unknown members: a typo ("/imu/gyros") must not read as "field absent".
    known_groups = {g.strip("/") for g in GROUPS} | {EXTRA_GROUP.strip("/")}
    for key in h.keys():
        full = "/" + key
        if full in BY_PATH:
            continue
        if key not in known_groups:
            raise SchemaError(f"{where}{full}: unknown member; expected fields "
                              f"{[f.path for f in FIELDS if f.group == '/']} and groups {list(GROUPS)} "
                              f"(user data goes under {EXTRA_GROUP})")
        if key == EXTRA_GROUP.strip("/"):
            continue
        if not isinstance(h[key], h5py.Group):
            raise SchemaError(f"{where}{full}: expected a group")
        for sub in h[key].keys():
            p = f"{full}/{sub}"
            if p not in BY_PATH:
                names = [f.name for f in ALL_FIELDS if f.group == full]
                raise SchemaError(f"{where}{p}: unknown field in {full}; expected one of {names}")
    for f in ALL_FIELDS:
        if f.path not in h:
            if f.required:
                raise SchemaError(f"{where}{f.path}: missing (required)")
            continue
        ds = h[f.path]
        if not isinstance(ds, h5py.Dataset):
            raise SchemaError(f"{where}{f.path}: expected a dataset, got a group")
        if ds.dtype != f.dtype:
            raise SchemaError(f"{where}{f.path}: expected dtype {f.dtype}, got {ds.dtype}")
        for key, want in (("units", f.units), ("frame", f.frame)):
            got = ds.attrs.get(key)
            if isinstance(got, bytes):
                got = got.decode("utf-8")
            if got is None:
                raise SchemaError(f"{where}{f.path}@{key}: missing attribute (expected {want!r})")
            if got != want:
                raise SchemaError(f"{where}{f.path}@{key}: expected {want!r}, got {got!r}")
    if "/encoder/counts" in h:
        ds = h["/encoder/counts"]
        if "counts_per_rev" not in ds.attrs:
            raise SchemaError(f"{where}/encoder/counts@counts_per_rev: missing attribute (int > 0)")
        c = ds.attrs["counts_per_rev"]
        if not np.issubdtype(np.asarray(c).dtype, np.integer) or np.asarray(c).shape != () or int(c) <= 0:
            raise SchemaError(f"{where}/encoder/counts@counts_per_rev: expected an int > 0, got {c!r}")
        meta["counts_per_rev"] = int(c)
    if "reference" in h:
        g = h["reference"]
        for key in ("source", "label"):
            v = g.attrs.get(key)
            if isinstance(v, bytes):
                v = v.decode("utf-8")
            if not isinstance(v, str):
                raise SchemaError(f"{where}/reference@{key}: missing string attribute "
                                  + ("(mocap, estimate or gps)" if key == "source" else "(where the reference came from)"))
            meta[f"reference_{key}"] = v
    meta["n_episodes"] = int(h["/time"].shape[0]) if h["/time"].ndim >= 1 else 0
    return meta


def _read_selection(h: h5py.File, meta: dict, sel) -> FlightLog:
    def get(path):
        if path not in h:
            return None
        ds = h[path]
        if ds.ndim == 0:
            return ds[()]
        try:
            return ds[sel]
        except OSError as e:
            if "checksum" in str(e).lower() or "filter" in str(e).lower():
                raise SchemaError(f"{path}: corrupted data: the Fletcher32 checksum does not match (the file was "
                                  f"damaged after it was written)") from None
            raise SchemaError(f"{path}: could not read the selected episodes from shape {ds.shape} ({e})") from None
        except (ValueError, TypeError) as e:
            raise SchemaError(f"{path}: could not read the selected episodes from shape {ds.shape} ({e})") from None

    kw = {f.attr: get(f.path) for f in FIELDS}
    truth = None
    if "truth" in h:
        truth = Truth(**{f.attr: get(f.path) for f in TRUTH_FIELDS})
    ref = None
    if "reference" in h:
        ref = Reference(source=meta["reference_source"], label=meta["reference_label"],
                        **{f.attr: get(f.path) for f in REFERENCE_FIELDS})
    return FlightLog(**kw, truth=truth, reference=ref, counts_per_rev=meta.get("counts_per_rev"),
                     vehicle_toml=meta["vehicle_toml"], generator_json=meta["generator_json"],
                     source=meta["source"])


def _selection(episodes, n: int, where: str):
    """An h5py selection (slice or sorted unique index array) and the reorder to apply after."""
    if episodes is None:
        return slice(None), None
    if isinstance(episodes, (int, np.integer)):
        i = int(episodes)
        if not -n <= i < n:
            raise SchemaError(f"{where}: episode {i} out of range (the file has {n})")
        i %= n
        return slice(i, i + 1), None
    if isinstance(episodes, slice):
        return slice(*episodes.indices(n)), None
    idx = np.asarray(episodes)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise SchemaError(f"{where}: boolean episode mask of shape {idx.shape}, the file has {n} episodes")
        idx = np.flatnonzero(idx)
    if idx.ndim != 1 or not (idx.size == 0 or np.issubdtype(idx.dtype, np.integer)):
        raise SchemaError(f"{where}: episodes must be an int, a slice or a 1-D sequence of ints, got {episodes!r}")
    if idx.size == 0:
        raise SchemaError(f"{where}: empty episode selection")
    if (idx < -n).any() or (idx >= n).any():
        raise SchemaError(f"{where}: episode index out of range {idx[(idx < -n) | (idx >= n)][:5].tolist()} "
                          f"(the file has {n})")
    idx = idx % n
    uniq, inv = np.unique(idx, return_inverse=True)
    return uniq, inv


def _reindex(log: FlightLog, inv) -> FlightLog:
    return log if inv is None else log.episodes(inv)


def _validated(log: FlightLog, where: str) -> FlightLog:
    try:
        return validate(log)
    except SchemaError as e:
        raise SchemaError(f"{where}{e}") from None


def read_log(path: str | os.PathLike, episodes=None) -> FlightLog:
    """Read and validate a log file.

    Args:
        path: the HDF5 file.
        episodes: an int, a slice, a sequence of ints or a boolean mask: read only
            those episodes (None: all).

    Returns:
        The ``FlightLog``.

    Raises:
        SchemaError: not a flight log, or a field that breaks the schema (names it).
        FileNotFoundError: no such file.
    """
    where = f"{path}: "
    with _open(path) as h:
        meta = _check_file(h, str(path) + ": ")
        sel, inv = _selection(episodes, meta["n_episodes"], str(path))
        try:
            log = _read_selection(h, meta, sel)
        except SchemaError as e:
            raise SchemaError(f"{where}{e}") from None
    return _reindex(_validated(log, where), inv)


def iter_log(path: str | os.PathLike, chunk_episodes: int = 256) -> Iterator[FlightLog]:
    """Read a large log a few episodes at a time (each chunk validated).

    Args:
        path: the HDF5 file.
        chunk_episodes: episodes per chunk.

    Returns:
        An iterator of ``FlightLog`` chunks, in episode order.

    Raises:
        SchemaError: as ``read_log``.
    """
    if int(chunk_episodes) < 1:
        raise SchemaError(f"chunk_episodes: expected an int >= 1, got {chunk_episodes!r}")
    where = f"{path}: "
    with _open(path) as h:
        meta = _check_file(h, str(path) + ": ")
        n = meta["n_episodes"]
        for e0 in range(0, n, int(chunk_episodes)):
            sel = slice(e0, min(n, e0 + int(chunk_episodes)))
            yield _validated(_read_selection(h, meta, sel), where)


def log_info(path: str | os.PathLike) -> dict:
    """Sizes, fields and metadata of a log file without reading its arrays.

    Args:
        path: the HDF5 file.

    Returns:
        A dict: ``n_episodes``, ``n_steps``, ``n_rotors``, ``fields`` (paths) and the
        root metadata (``vehicle_toml``, ``generator_json``, ``source``, ...).

    Raises:
        SchemaError: not a flight log.
    """
    with _open(path) as h:
        meta = _check_file(h, str(path) + ": ")
        t = h["/time"]
        fields = [f.path for f in ALL_FIELDS if f.path in h]
        r = next((h[p].shape[-1] for p in ("/rotor/speed", "/rotor/pwm") if p in h), None)
        return {"n_episodes": int(t.shape[0]), "n_steps": int(t.shape[1]) if t.ndim == 2 else None,
                "n_rotors": r, "fields": fields, **meta}
