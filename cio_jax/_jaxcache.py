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
multi-threaded process, nor across upgrades); the cache is capped at ``MAX_BYTES``
(least recently used entries evicted).
"""

from __future__ import annotations

import hashlib
import os

#: compilations shorter than this are not written (a load costs ~0.1 s)
MIN_COMPILE_S = 0.5
#: the cache's size cap in bytes (JAX evicts the least recently used entries)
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


def enable() -> str | None:
    """Turn the persistent cache on for this process; returns the directory used, or
    None (disabled, or not writable: then it only costs the compiles)."""
    d = cache_dir()
    if d is None:
        return None
    import jax

    d = subdir(d)
    try:
        os.makedirs(d, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
        if hasattr(jax.config, "jax_compilation_cache_max_size") and _has_filelock():
            # (JAX enforces the cap through filelock, a dependency; without it every
            # cache read would fail, so the cap is left off rather than the cache)
            jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    except (OSError, AttributeError, ValueError):
        return None
    return d


def _has_filelock() -> bool:
    try:
        import filelock  # noqa: F401
    except ImportError:
        return False
    return True
