"""HDF5 reading and writing of the flight-log schema (h5py).

Writes are atomic: data go to a temporary file in the destination's directory,
which replaces the destination (``os.replace``) only once it is complete and
closed.  An exception part-way (including KeyboardInterrupt and the CLI's SIGTERM
exception) leaves neither a partial file nor the temporary, and an existing file at
the destination intact.  An OS error while writing (disk full, file-size limit,
permission) becomes ``LogWriteError`` naming the destination.  The final file gets
the usual permissions (0666 minus the umask), not the temporary's 0600.

Every dataset carries a Fletcher32 checksum, so a flipped byte is detected on
read (``SchemaError`` naming the field).  Chunks hold at most the episodes of the
first appended chunk, so a 4-episode file is not padded to a 512 KiB chunk per field.

``LogWriter`` streams: each ``append(chunk)`` grows the episode axis of resizable,
chunked datasets, so 1e4-1e5 episodes are written with memory bounded by one chunk.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from cio_jax.errors import CioError, SchemaError
from cio_jax.io._schema import (
    ALL_FIELDS,
    BY_PATH,
    EXTRA_GROUP,
    FIELDS,
    GROUPS,
    REFERENCE_FIELDS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    TRUTH_FIELDS,
    FlightLog,
    Reference,
    Truth,
    _check_compatible,
    _signature,
    check_array,
    get_field,
    present_fields,
    validate,
)

# Target size of one HDF5 chunk [bytes] (h5py's advice: 10 KiB - 1 MiB).
_CHUNK_BYTES = 1 << 19


class LogWriteError(CioError):
    """Writing a log failed for an OS reason (disk full, permission, file-size limit)."""


def _write_error(path, e: OSError) -> LogWriteError:
    import errno

    what = e.strerror or str(e)
    if e.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", -1)):
        what = "no space left on the device"
    elif e.errno == errno.EFBIG:
        what = "file too large (file system or process file-size limit)"
    elif "space" in str(e).lower():
        what = f"no space left on the device ({e})"
    return LogWriteError(f"{path}: could not write the log: {what}; nothing was written")


def _umask_mode() -> int:
    from cio_jax.files import umask_mode

    return umask_mode()


def _chunks(shape: tuple, itemsize: int) -> tuple:
    """Chunk shape for a dataset (E, T, ...): whole episodes when they fit the target,
    never more episodes than ``shape[0]`` (the first chunk appended)."""
    T = shape[1]
    inner = int(np.prod(shape[2:], dtype=np.int64)) * itemsize
    per_ep = max(1, T * inner)
    if per_ep <= _CHUNK_BYTES:
        return (max(1, min(int(shape[0]), _CHUNK_BYTES // per_ep)),) + tuple(shape[1:])
    ct = max(1, _CHUNK_BYTES // max(1, inner))
    return (1, min(T, ct)) + tuple(shape[2:])


class LogWriter:
    """Stream episodes into one HDF5 log file.

    ::

        with LogWriter("runs.h5") as w:
            for chunk in chunks:          # FlightLogs with the same fields, T, metadata
                w.append(chunk)

    The first chunk fixes the fields present, T, n_rotors, counts_per_rev and the
    metadata; later chunks must agree (``SchemaError`` otherwise).  Metadata given
    here (``vehicle_toml``, ``generator_json``, ``source``) replace the chunks' own
    values (so a simulator can append bare chunks).  Every chunk is validated.
    ``compression``: None (default, fastest), "lzf" or "gzip".
    The file appears at ``path`` only when the ``with`` block ends without an
    exception (or on ``close()``); otherwise nothing is left behind.
    """

    def __init__(self, path: str | os.PathLike, *, vehicle_toml: str | None = None,
                 generator_json: str | None = None, source: str | None = None,
                 compression: str | None = None):
        self.path = Path(path)
        self._meta = {k: v for k, v in (("vehicle_toml", vehicle_toml), ("generator_json", generator_json),
                                        ("source", source)) if v is not None}
        if compression not in (None, "lzf", "gzip"):
            raise SchemaError(f"compression: expected None, 'lzf' or 'gzip', got {compression!r}")
        self._compression = compression
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if not parent.is_dir():
            raise FileNotFoundError(f"{self.path}: directory {str(parent)!r} does not exist")
        if self.path.is_dir():
            raise LogWriteError(f"{self.path}: is a directory, expected a file name")
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=parent)
        except OSError as e:
            raise _write_error(self.path, e) from None
        os.close(fd)
        self._tmp = Path(tmp)
        from cio_jax.files import register_temporary

        register_temporary(self._tmp)  # removed by the CLI's SIGTERM watchdog if the main thread is stuck
        try:
            self._h5 = h5py.File(self._tmp, "w")
        except OSError as e:
            self._tmp.unlink(missing_ok=True)
            raise _write_error(self.path, e) from None
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self._sig: dict | None = None
        self._n = 0
        self._done = False

    @property
    def n_episodes(self) -> int:
        return self._n

    def append(self, chunk: FlightLog) -> None:
        if self._done:
            raise SchemaError(f"{self.path}: LogWriter is closed")
        if self._meta:
            chunk = chunk.replace(**self._meta)
        validate(chunk)
        self._check_room(chunk)
        try:
            if self._sig is None:
                self._sig = _signature(chunk)
                self._create(chunk)
            else:
                _check_compatible(self._sig, chunk, f"{self.path}: chunk at episode {self._n}")
            e0, e1 = self._n, self._n + chunk.n_episodes
            for f in present_fields(chunk):
                ds = self._h5[f.path]
                ds.resize(e1, axis=0)
                ds[e0:e1] = get_field(chunk, f.path)
        except OSError as e:
            self._abort(neutralise=True)
            raise _write_error(self.path, e) from None
        except BaseException:
            self._abort()
            raise
        self._n = e1

    def _create(self, log: FlightLog) -> None:
        h = self._h5
        h.attrs["schema"] = SCHEMA_NAME
        h.attrs["schema_version"] = np.int64(SCHEMA_VERSION)
        h.attrs["vehicle_toml"] = log.vehicle_toml
        h.attrs["generator_json"] = log.generator_json
        h.attrs["source"] = log.source
        for f in present_fields(log):
            x = get_field(log, f.path)
            shape = (0,) + x.shape[1:]
            ds = h.create_dataset(f.path, shape=shape, maxshape=(None,) + x.shape[1:], dtype=f.dtype,
                                  chunks=_chunks(x.shape, f.dtype.itemsize), compression=self._compression,
                                  fletcher32=True)
            ds.attrs["units"] = f.units
            ds.attrs["frame"] = f.frame
            ds.attrs["description"] = f.doc
            if f.path == "/encoder/counts":
                ds.attrs["counts_per_rev"] = np.int64(log.counts_per_rev)
        if log.reference is not None:
            h["/reference"].attrs["source"] = log.reference.source
            h["/reference"].attrs["label"] = log.reference.label

    def close(self) -> None:
        """Finish the file and move it into place."""
        if self._done:
            return
        self._done = True
        if self._sig is None:
            self._abort()
            raise SchemaError(f"{self.path}: no episodes were appended; nothing written")
        try:
            self._h5.close()
        except OSError as e:
            self._abort(neutralise=True)
            raise _write_error(self.path, e) from None
        except BaseException:
            self._abort(neutralise=True)
            raise
        try:
            os.chmod(self._tmp, _umask_mode())
            os.replace(self._tmp, self.path)
        except OSError as e:
            self._tmp.unlink(missing_ok=True)
            raise _write_error(self.path, e) from None
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise

    def _check_room(self, chunk: FlightLog) -> None:
        """Refuse a chunk that cannot fit (process file-size limit, free disk space)
        before writing it: HDF5 does not recover from a failed write (it retries its
        buffers on every close and can crash the interpreter)."""
        import errno

        nbytes = sum(int(np.asarray(get_field(chunk, f.path)).nbytes) for f in present_fields(chunk))
        need = int(1.05 * nbytes) + (256 << 10)   # chunk index, attributes, metadata
        total = getattr(self, "_bytes", 0) + need
        try:
            import resource

            soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
            if soft == resource.RLIM_INFINITY:
                soft = None
        except (ImportError, ValueError, OSError):
            soft = None
        if soft is not None and total > soft:
            self._abort()
            raise _write_error(self.path, OSError(errno.EFBIG, "file too large")) from None
        try:
            st = os.statvfs(self._tmp.parent)
            free = st.f_bavail * st.f_frsize
        except OSError:
            free = None
        if free is not None and need > free:
            self._abort()
            raise _write_error(self.path, OSError(errno.ENOSPC, "no space left")) from None
        self._bytes = total

    def _neutralise(self) -> None:
        """After a failed write (disk full, EFBIG) HDF5 keeps dirty buffers it retries on
        every close and at exit, and crashes the interpreter.  Point its file
        descriptor at /dev/null, so those writes succeed into nothing; the temporary
        is removed anyway."""
        try:
            fd = self._h5.id.get_vfd_handle()
            null = os.open(os.devnull, os.O_RDWR)
            try:
                os.dup2(null, fd)
            finally:
                os.close(null)
        except Exception:
            pass

    def _abort(self, neutralise: bool = False) -> None:
        self._done = True
        if neutralise:
            self._neutralise()
        try:
            self._h5.close()
        except Exception:  # a failed flush on close (disk full): the temporary goes anyway
            pass
        finally:
            self._tmp.unlink(missing_ok=True)

    def abort(self) -> None:
        """Discard everything written so far (no file is created)."""
        if not self._done:
            self._abort()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __del__(self):  # an unclosed writer never leaves its temporary behind
        try:
            if not self._done:
                self._abort()
        except Exception:
            pass


def write_log(path: str | os.PathLike, log: FlightLog, *, compression: str | None = None) -> Path:
    """Validate ``log`` and write it to ``path`` atomically.  Returns the path."""
    validate(log)
    with LogWriter(path, compression=compression) as w:
        w.append(log)
    return Path(path)


# --------------------------------------------------------------------------- reading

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
    from cio_jax.io._sniff import IMPORTER, KIND_NAMES, sniff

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
    """Read and validate a log; ``episodes`` (int, slice, sequence of ints or a
    boolean mask) reads only those episodes.  Raises ``SchemaError`` naming the field."""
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
    """Read a large log ``chunk_episodes`` episodes at a time (each chunk validated)."""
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
    """Sizes, fields and metadata of a log file without reading its arrays."""
    with _open(path) as h:
        meta = _check_file(h, str(path) + ": ")
        t = h["/time"]
        fields = [f.path for f in ALL_FIELDS if f.path in h]
        r = next((h[p].shape[-1] for p in ("/rotor/speed", "/rotor/pwm") if p in h), None)
        return {"n_episodes": int(t.shape[0]), "n_steps": int(t.shape[1]) if t.ndim == 2 else None,
                "n_rotors": r, "fields": fields, **meta}


__all__ = ["LogWriteError", "LogWriter", "write_log", "read_log", "iter_log", "log_info", "check_array"]
