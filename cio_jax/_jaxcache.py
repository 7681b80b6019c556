"""The persistent XLA compilation cache of ``cio`` processes and sweep workers.

JAX can keep compiled executables on disk and load them in a later process instead of
compiling again (``jax_compilation_cache_dir``).  It is a process-wide setting, so the
package turns it on only in processes it owns: the ``cio`` command itself (a console
run, not ``cio_jax.cli.main([...])`` called from Python) and the sweep's spawned worker
processes.  A notebook or a test session that imports ``cio_jax`` keeps JAX's own
default (off) unless it sets the option itself.

``CIO_JAX_CACHE``: the directory (default ``~/.cache/cio_jax/jax``); ``off`` (or empty,
``none``, ``0``) disables it.  ``CIO_SWEEP_JAX_CACHE``, its earlier name, is still read
when ``CIO_JAX_CACHE`` is unset.  Entries go into one subdirectory per jaxlib version
and ``XLA_FLAGS`` (a sweep worker's single-threaded executables are never loaded by a
multi-threaded process, nor across upgrades).  ``CIO_JAX_CACHE_MIN_S`` (default
``MIN_COMPILE_S``): compilations shorter than this are not written.

Size: when ``enable`` finds the subdirectory over ``MAX_BYTES`` it deletes the oldest
entries (by modification time) down to three quarters of it.  JAX's own cap
(``jax_compilation_cache_max_size``) is not used: it keeps a second "-atime" file per
entry, and an entry whose writer was killed between the two files (a SIGKILLed sweep
worker) makes every later eviction fail.
"""

from __future__ import annotations

import hashlib
import os

#: compilations shorter than this are not written: 0, every one, the eager operations too
#: (each load takes milliseconds; a warm `cio tune` reached its first step in 9.7
#: against 16.7 s, under load, with the 127 small entries, 1.4 MB, loaded instead of compiled)
MIN_COMPILE_S = 0.0
#: the size at which ``enable`` prunes the oldest entries (to 3/4 of it)
MAX_BYTES = 2 * 2**30


def cache_dir() -> str | None:
    """The configured cache directory (without the per-configuration subdirectory), or
    None when disabled."""
    d = os.environ.get("CIO_JAX_CACHE")
    if d is None:
        d = os.environ.get("CIO_SWEEP_JAX_CACHE")
    if d is None:
        d = os.path.join(os.path.expanduser("~"), ".cache", "cio_jax", "jax")
    return None if d.strip().lower() in ("", "off", "none", "0") else d


def subdir(d: str) -> str:
    """``d``'s subdirectory for this jaxlib and ``XLA_FLAGS``."""
    import jaxlib

    key = f"{getattr(jaxlib, '__version__', '')} {os.environ.get('XLA_FLAGS', '')}"
    return os.path.join(d, hashlib.sha256(key.encode()).hexdigest()[:12])


def _writable(d: str) -> bool:
    import tempfile

    try:
        os.makedirs(d, exist_ok=True)
        fd, p = tempfile.mkstemp(dir=d, prefix=".probe-")
        os.close(fd)
        os.unlink(p)
    except OSError:
        return False
    return True


def prune(d: str, max_bytes: int = MAX_BYTES) -> int:
    """Delete the oldest files of ``d`` until it holds at most 3/4 of ``max_bytes``
    when it holds more than ``max_bytes``; returns the bytes freed.  A file another
    process is reading may go: that process recompiles (JAX treats an unreadable
    entry as a miss)."""
    try:
        entries = []
        with os.scandir(d) as it:
            for e in it:
                if e.is_file(follow_symlinks=False):
                    st = e.stat(follow_symlinks=False)
                    entries.append((st.st_mtime, st.st_size, e.path))
    except OSError:
        return 0
    total = sum(s for _, s, _ in entries)
    if total <= max_bytes:
        return 0
    freed = 0
    for _, size, path in sorted(entries):
        if total - freed <= 0.75 * max_bytes:
            break
        try:
            os.unlink(path)
            freed += size
        except OSError:
            pass
    return freed


def _min_compile_s() -> float:
    v = os.environ.get("CIO_JAX_CACHE_MIN_S")
    try:
        return MIN_COMPILE_S if v is None else max(0.0, float(v))
    except ValueError:
        return MIN_COMPILE_S


def enable() -> str | None:
    """Turn the persistent cache on for this process; returns the directory used, or
    None (disabled, or not writable: then it only costs the compiles)."""
    d = cache_dir()
    if d is None:
        return None
    d = subdir(d)
    if not _writable(d):   # (a read-only cache would print a warning per compile)
        return None
    prune(d)
    import jax

    try:
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", _min_compile_s())
    except (AttributeError, ValueError):
        return None
    return d
