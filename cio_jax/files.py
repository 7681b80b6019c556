"""Writing output files: the one atomic-write helper, and the machine's memory.

Every file the package writes (figures, GIFs, CSV, JSON, TOML, YAML, NPZ; the HDF5
logs use the same naming and permissions in ``cio_jax.io``) goes through
``atomic_path``: the data go to a hidden temporary beside the destination
(``.NAME.XXXX.tmp``), which replaces it (``os.replace``) only when complete.  An
exception on the way -- an OS error, a bug, ``KeyboardInterrupt`` (SIGINT) or the
CLI's SIGTERM exception -- removes the temporary and leaves an existing file at the
destination untouched.  The final file gets the usual permissions (0666 minus the
umask), not the temporary's 0600.  An OS error is a ``WriteError`` naming the file.

This module sits below every stage (it imports only the standard library and
``cio_jax.errors``), so the io layer, the stages, the sweeps and the CLI share it
(``LogWriter``, whose file stays open across appends, uses the same
``new_temporary`` / ``commit_temporary`` / ``remove_temporary``)::

    with atomic_path("out/fig.png") as tmp:    # tmp: a path in out/, same suffix rules
        fig.savefig(tmp, format="png")
    write_bytes_atomic(path, data) / write_text_atomic(path, text)
    save_figure(fig, path, **savefig_kwargs)   # format from the destination's suffix
    umask_mode()                               # 0666 minus the umask
    available_memory() / human_bytes(n)
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import tempfile
from pathlib import Path

from cio_jax.errors import WriteError

# Figure formats every writer accepts (matplotlib backends we rely on, imageio for GIF).
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def umask_mode() -> int:
    """The mode of a file created with ``open()``.

    Returns:
        0666 minus the process's umask.
    """
    m = os.umask(0)
    os.umask(m)
    return 0o666 & ~m


def os_error_text(e: OSError) -> str:
    """What an OS error means, in words: the one wording of every writer and the CLI.

    Args:
        e: the error (``errno`` and ``strerror`` are read; the file name is not part
            of the text: callers name the file themselves).

    Returns:
        "no space left on the device" (ENOSPC, EDQUOT, or an error that says so
        without an errno, as HDF5's do), "file too large for the file system or the
        process's file-size limit" (EFBIG), else the error's own text.
    """
    what = e.strerror or str(e)
    if e.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", -1)):
        what = "no space left on the device"
    elif e.errno == errno.EFBIG:
        what = "file too large for the file system or the process's file-size limit"
    elif "space" in str(e).lower():
        what = f"no space left on the device ({e})"
    return what


# Temporaries being written now: a SIGTERM whose exception cannot reach the main thread
# in time (it is inside a long native call: an XLA compile) removes them before exiting.
_LIVE: set = set()


def register_temporary(path) -> None:
    """Remember a temporary being written (removed by ``remove_live_temporaries``).

    Args:
        path: the temporary.
    """
    _LIVE.add(Path(path))


def discard_temporary(path) -> None:
    """Forget a temporary (it was moved into place or removed).

    Args:
        path: the temporary.
    """
    _LIVE.discard(Path(path))


def remove_live_temporaries() -> None:
    """Remove every temporary still being written (the CLI's SIGTERM watchdog)."""
    for p in list(_LIVE):
        try:
            p.unlink(missing_ok=True)
        except OSError:
            pass


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def new_temporary(path) -> Path:
    """A hidden temporary beside ``path`` (``.NAME.XXXX.tmp``), registered for removal.

    Args:
        path: the destination the temporary will replace.

    Returns:
        The temporary's path (an empty file, mode 0600).

    Raises:
        OSError: the temporary cannot be created (callers name the destination).
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    os.close(fd)
    tmp = Path(tmp)
    register_temporary(tmp)
    return tmp


def commit_temporary(tmp, path, *, fsync: bool = False) -> None:
    """Move a complete temporary into place: umask permissions, then ``os.replace``.

    Args:
        tmp: the temporary (from ``new_temporary``).
        path: the destination.
        fsync: flush the data and the directory entry to the disk.

    Raises:
        OSError: the move failed; the temporary is removed and ``path`` untouched.
    """
    parent = Path(path).parent if str(Path(path).parent) else Path(".")
    try:
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        discard_temporary(tmp)
    if fsync:
        _fsync_dir(parent)


def remove_temporary(tmp) -> None:
    """Remove a temporary that will not be committed, and forget it.

    Args:
        tmp: the temporary.
    """
    Path(tmp).unlink(missing_ok=True)
    discard_temporary(tmp)


@contextlib.contextmanager
def atomic_path(path, *, fsync: bool = False):
    """A temporary path beside ``path`` that replaces it when the block completes.

    Args:
        path: the destination.
        fsync: flush the data and the directory entry to the disk.

    Returns:
        A context manager yielding the temporary's path: on a normal exit it replaces
        ``path`` (umask permissions), on any exception (signals included) it is removed.

    Raises:
        WriteError: an OS error creating, writing or moving the file (names ``path``).
    """
    path = Path(path)
    try:
        tmp = new_temporary(path)
    except OSError as e:
        raise WriteError(f"{path}: cannot write: {os_error_text(e)}") from None
    try:
        yield tmp
        commit_temporary(tmp, path, fsync=fsync)
    except OSError as e:
        remove_temporary(tmp)
        raise WriteError(f"{path}: cannot write: {os_error_text(e)}; nothing was written") from None
    except BaseException:
        remove_temporary(tmp)
        raise


def write_bytes_atomic(path, data: bytes, *, fsync: bool = False) -> Path:
    """Write bytes to a file atomically (``atomic_path``).

    Args:
        path: the destination.
        data: the bytes.
        fsync: flush the data and the directory entry to the disk.

    Returns:
        The destination.

    Raises:
        WriteError: an OS error (names the file; nothing is written).
    """
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path, text: str, *, fsync: bool = False) -> Path:
    """Write UTF-8 text to a file atomically (``atomic_path``).

    Args:
        path: the destination.
        text: the text.
        fsync: flush the data and the directory entry to the disk.

    Returns:
        The destination.

    Raises:
        WriteError: an OS error (names the file; nothing is written).
    """
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def file_sha256(path) -> str:
    """The SHA-256 of a file's bytes, read in 1 MiB chunks.

    Args:
        path: the file.

    Returns:
        The digest in hex.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def figure_format(path) -> str:
    """The figure format of a destination path, from its suffix.

    Args:
        path: the destination.

    Returns:
        "png", "pdf" or "svg".

    Raises:
        WriteError: another suffix.
    """
    suf = Path(path).suffix.lower()
    if suf not in FIGURE_SUFFIXES:
        raise WriteError(f"{path}: unsupported figure format {suf or '(none)'!r}; expected "
                         f"{', '.join(FIGURE_SUFFIXES)}")
    return suf[1:]


def save_figure(fig, path, **kwargs) -> str:
    """Save a matplotlib figure through ``atomic_path`` and close it.

    Args:
        fig: the figure.
        path: the destination (.png, .pdf, .svg: the format).
        **kwargs: passed to ``fig.savefig``.

    Returns:
        ``str(path)``.

    Raises:
        WriteError: an unsupported suffix, or an OS error (nothing is written).
    """
    import matplotlib.pyplot as plt

    fmt = figure_format(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, **kwargs)
    finally:
        plt.close(fig)
    return str(path)


def save_gif(path, frames, **kwargs) -> str:
    """Save an animated GIF (imageio) through ``atomic_path``.

    Args:
        path: the destination.
        frames: the frames (arrays).
        **kwargs: passed to ``imageio.mimsave``.

    Returns:
        ``str(path)``.

    Raises:
        WriteError: an OS error (nothing is written).
    """
    import imageio.v2 as imageio

    with atomic_path(path) as tmp:
        imageio.mimsave(tmp, frames, format="GIF", **kwargs)
    return str(path)


def available_memory() -> int:
    """Bytes of RAM available now.

    Returns:
        MemAvailable; else the total physical memory; else 8 GiB.
    """
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def human_bytes(n: float) -> str:
    """A byte count in words.

    Args:
        n: bytes.

    Returns:
        Three significant digits and a decimal unit, e.g. "1.5 GB".
    """
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} EB"


__all__ = ["register_temporary", "discard_temporary", "remove_live_temporaries", "new_temporary", "commit_temporary",
           "remove_temporary", "FIGURE_SUFFIXES", "umask_mode", "os_error_text", "atomic_path", "write_bytes_atomic",
           "write_text_atomic", "file_sha256", "figure_format", "save_figure", "save_gif", "available_memory",
           "human_bytes"]
