"""Writing the flight-log schema to HDF5 (h5py): ``LogWriter`` and ``write_log``.

Writes are atomic: data go to a temporary file in the destination's directory,
which replaces the destination (``os.replace``) only once it is complete and
closed (``cio_jax.files``' temporaries).  An exception part-way (including
KeyboardInterrupt and the CLI's SIGTERM exception) leaves neither a partial file nor
the temporary, and an existing file at the destination intact.  An OS error while
writing (disk full, file-size limit, permission) becomes ``WriteError`` naming the
destination.  The final file gets the usual permissions (0666 minus the umask), not
the temporary's 0600.

Every dataset carries a Fletcher32 checksum, so a flipped byte is detected on
read (``SchemaError`` naming the field).  Chunks hold at most the episodes of the
first appended chunk, so a 4-episode file is not padded to a 512 KiB chunk per field.

``LogWriter`` streams: each ``append(chunk)`` grows the episode axis of resizable,
chunked datasets, so 1e4-1e5 episodes are written with memory bounded by one chunk.
"""

from __future__ import annotations

import errno
import os
import resource
from pathlib import Path

import h5py
import numpy as np

from cio_jax.errors import SchemaError, WriteError
from cio_jax.files import commit_temporary, new_temporary, os_error_text, remove_temporary
from cio_jax.io._fields import SCHEMA_NAME, SCHEMA_VERSION
from cio_jax.io._schema import FlightLog, _check_compatible, _signature, get_field, present_fields
from cio_jax.io._validate import validate

# Target size of one HDF5 chunk [bytes] (h5py's advice: 10 KiB - 1 MiB).
_CHUNK_BYTES = 1 << 19


def _write_error(path, e: OSError) -> WriteError:
    return WriteError(f"{path}: could not write the log: {os_error_text(e)}; nothing was written")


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
    metadata; later chunks must agree (``SchemaError`` otherwise).  Every chunk is
    validated.  The file appears at ``path`` only when the ``with`` block ends without
    an exception (or on ``close()``); otherwise nothing is left behind.

    Args:
        path: the destination HDF5 file.
        vehicle_toml: replaces the chunks' own ``vehicle_toml`` (so a simulator can
            append bare chunks); likewise ``generator_json`` and ``source``.
        generator_json: see ``vehicle_toml``.
        source: see ``vehicle_toml``.
        compression: None (default, fastest), "lzf" or "gzip".

    Raises:
        SchemaError: an unknown compression.
        WriteError: ``path`` is a directory, or the temporary cannot be created.
        FileNotFoundError: the destination's directory does not exist.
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
            raise WriteError(f"{self.path}: is a directory, expected a file name")
        try:
            # registered: removed by the CLI's SIGTERM watchdog if the main thread is stuck
            self._tmp = new_temporary(self.path)
        except OSError as e:
            raise _write_error(self.path, e) from None
        try:
            self._h5 = h5py.File(self._tmp, "w")
        except OSError as e:
            remove_temporary(self._tmp)
            raise _write_error(self.path, e) from None
        except BaseException:
            remove_temporary(self._tmp)
            raise
        self._sig: dict | None = None
        self._n = 0
        self._done = False

    @property
    def n_episodes(self) -> int:
        return self._n

    def append(self, chunk: FlightLog) -> None:
        """Validate a chunk of episodes and append it.

        Args:
            chunk: a ``FlightLog`` with the first chunk's fields, T and metadata.

        Raises:
            SchemaError: the chunk breaks the schema or differs from the first chunk.
            WriteError: an OS error, or a chunk that cannot fit (file-size limit, free
                disk space); the temporary is removed.
        """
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
        """Finish the file and move it into place.

        Raises:
            SchemaError: no episodes were appended (nothing is written).
            WriteError: an OS error (nothing is written).
        """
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
            commit_temporary(self._tmp, self.path)
        except OSError as e:
            raise _write_error(self.path, e) from None

    def _check_room(self, chunk: FlightLog) -> None:
        """Refuse a chunk that cannot fit (process file-size limit, free disk space)
        before writing it: HDF5 does not recover from a failed write (it retries its
        buffers on every close and can crash the interpreter)."""
        nbytes = sum(int(np.asarray(get_field(chunk, f.path)).nbytes) for f in present_fields(chunk))
        need = int(1.05 * nbytes) + (256 << 10)   # chunk index, attributes, metadata
        total = getattr(self, "_bytes", 0) + need
        try:
            soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
            if soft == resource.RLIM_INFINITY:
                soft = None
        except (ValueError, OSError):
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
            remove_temporary(self._tmp)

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
    """Validate a log and write it atomically.

    Args:
        path: the destination HDF5 file.
        log: the log.
        compression: None (fastest), "lzf" or "gzip".

    Returns:
        The path written.

    Raises:
        SchemaError: the log breaks the schema.
        WriteError: an OS error while writing (nothing is left behind).
    """
    validate(log)
    with LogWriter(path, compression=compression) as w:
        w.append(log)
    return Path(path)

