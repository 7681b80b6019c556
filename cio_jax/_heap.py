"""Return freed heap memory to the operating system between streamed chunks.

A streaming loop (``sim.simulate``: simulate a chunk, write it, drop it, repeat)
allocates and frees the same large NumPy arrays once per chunk.  glibc's allocator
keeps freed memory in its heaps for reuse, and after the first large ``free`` it
raises its mmap threshold, so later arrays of that size come from the heap too; the
heap then fragments and the process's resident memory creeps up with the number of
chunks even though no chunk outlives its turn (measured, 10⁴ wall episodes in chunks
of 256: peak RSS 835 MB after the first chunk and 992 MB at the end; with
``trim_heap`` after every chunk 817 MB, set by the first chunk, and the resident set
between chunks 550–650 MB instead of 800–870; BENCHMARKS.md).  ``malloc_trim(0)``
hands the free pages back.  Elsewhere (macOS, musl) it is a no-op.

``peak_rss_mb`` is this process's own peak resident set (the benchmarks report it).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_LIBC: ctypes.CDLL | None | bool = None


def _glibc():
    global _LIBC
    if _LIBC is None:
        _LIBC = False
        if sys.platform.startswith("linux"):
            try:
                lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                lib.malloc_trim.argtypes = [ctypes.c_size_t]
                lib.malloc_trim.restype = ctypes.c_int
                _LIBC = lib
            except (OSError, AttributeError):   # not glibc (musl has no malloc_trim)
                _LIBC = False
    return _LIBC or None


def trim_heap() -> bool:
    """``malloc_trim(0)``: give the allocator's free memory back to the OS.  Returns
    True when glibc released something, False when nothing was released or the C
    library has no ``malloc_trim``."""
    lib = _glibc()
    return bool(lib.malloc_trim(0)) if lib is not None else False


def peak_rss_mb() -> float:
    """This process's peak resident set [MB]: ``VmHWM`` on Linux, not ``ru_maxrss``,
    which Linux carries across ``execve`` (a child's ``ru_maxrss`` starts at its parent's
    peak: a child of an 800 MB parent reported 827 MB with a VmHWM of 14 MB);
    ``ru_maxrss`` elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0   # bytes on macOS, KiB elsewhere
