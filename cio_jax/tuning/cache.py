"""The tune's compiled programs kept across processes: each program (the optimiser
step, the identifiability rule's vmapped gradient, the forward pass) is exported with
``jax.export`` on its first use for a signature, serialized next to the persistent
XLA compilation cache, and a later process with the same signature loads it instead
of tracing the Python again; its compilation is then a hit of the persistent cache.

The key: the program's name and static setting (filter configuration, what is tuned,
loss, truth states, checkpoint segment, optimiser), the shapes and dtypes of every
input, the package's version and the hash of its sources, and the versions of JAX and
jaxlib.  Only where the persistent cache is on (the ``cio`` command: ``CIO_JAX_CACHE``,
docs/cli.md) or ``EXPORT_DIR`` is set; elsewhere the programs are plain ``jax.jit``.
``STATS`` counts hits (loaded), misses (traced and exported), writes and fallbacks (a
program that could not be exported: it runs traced, as without a cache).
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
from typing import Any, Callable

import jax

import cio_jax
from cio_jax import files
from cio_jax.errors import WriteError

#: a directory for the exported programs that overrides the default (tests); None:
#: ``<jax_compilation_cache_dir>/cio-tune-exported`` when that cache is on
EXPORT_DIR: str | None = None
#: the exported programs kept at most (the oldest deleted beyond)
MAX_FILES = 64
#: hits (loaded from disk), misses (traced and exported), writes, fallbacks
STATS = {"hits": 0, "misses": 0, "writes": 0, "fallbacks": 0}


def export_dir() -> str | None:
    """Where exported programs are kept: ``EXPORT_DIR``, else a subdirectory of the
    persistent compilation cache when it is on, else None (no export)."""
    if EXPORT_DIR is not None:
        return EXPORT_DIR
    d = getattr(jax.config, "jax_compilation_cache_dir", None)
    return os.path.join(d, "cio-tune-exported") if d else None


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 of the package's Python sources (a program traced from other sources
    is another program)."""
    h = hashlib.sha256(f"{cio_jax.__version__} {jax.__version__}".encode())
    root = pathlib.Path(cio_jax.__file__).parent
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _prune(d: str) -> None:
    try:
        files = sorted((e.stat().st_mtime, e.path) for e in os.scandir(d) if e.name.endswith(".jaxexp"))
    except OSError:
        return
    for _, path in files[:max(0, len(files) - MAX_FILES)]:
        try:
            os.unlink(path)
        except OSError:
            pass


class CachedProgram:
    """``jax.jit(fn)`` whose traced program is kept on disk per input signature.

    Args:
        name: the program's name (part of the key).
        static: the static setting's text (part of the key; ``repr`` of frozen
            dataclasses and tuples).
        fn: the Python function of pytrees.
        out_tree: ``out_tree(args) -> treedef`` of ``fn``'s output (known without
            tracing: the step returns θ, the optimiser state, the loss and θ's gradient).
    """

    def __init__(self, name: str, static: str, fn: Callable, out_tree: Callable):
        self.name, self.static, self.fn, self.out_tree = name, static, fn, out_tree
        self._jit = jax.jit(fn)
        self._calls: dict = {}

    def _cache_size(self) -> int:
        return self._jit._cache_size() + len(self._calls)

    def __call__(self, *args) -> Any:
        # every input committed to the first device: with several CPU devices
        # (``cio_jax.use_cpu_cores``) jit keys its compilations by committed-ness too, and a
        # step fed its own (committed) outputs after fresh (uncommitted) inputs compiled
        # the whole program again
        leaves, tree = jax.tree_util.tree_flatten(args)
        leaves = jax.device_put(leaves, jax.devices()[0])
        args = jax.tree_util.tree_unflatten(tree, leaves)
        d = export_dir()
        if d is None:
            return self._jit(*args)
        sig = (tree, tuple((tuple(jax.numpy.shape(a)), str(jax.numpy.result_type(a))) for a in leaves))
        call = self._calls.get(sig)
        if call is None:
            call = self._calls[sig] = self._load_or_export(d, tree, leaves, sig)
        if call is self._jit:
            return self._jit(*args)
        return jax.tree_util.tree_unflatten(self.out_tree(args), call(*leaves))

    def key(self, sig) -> str:
        """The file name of the signature's program."""
        text = repr((self.name, self.static, str(sig[0]), sig[1], source_hash(), jax.__version__,
                     getattr(jax.lib, "__version__", "")))
        return hashlib.sha256(text.encode()).hexdigest()[:32] + ".jaxexp"

    def _load_or_export(self, d, tree, leaves, sig):
        path = os.path.join(d, self.key(sig))
        try:
            with open(path, "rb") as f:
                exp = jax.export.deserialize(bytearray(f.read()))
            STATS["hits"] += 1
            return jax.jit(exp.call)
        except (OSError, ValueError, TypeError):
            pass
        fn = self.fn

        def flat(*ls):
            return jax.tree_util.tree_leaves(fn(*jax.tree_util.tree_unflatten(tree, ls)))

        try:
            specs = [jax.ShapeDtypeStruct(s, dt) for s, dt in sig[1]]
            exp = jax.export.export(jax.jit(flat))(*specs)
            blob = exp.serialize()
        except Exception:   # noqa: BLE001 - a program export cannot serialize runs as plain jit
            STATS["fallbacks"] += 1
            return self._jit
        STATS["misses"] += 1
        try:
            os.makedirs(d, exist_ok=True)
            files.write_bytes_atomic(path, blob)
            STATS["writes"] += 1
            _prune(d)
        except (OSError, WriteError):   # a cache that cannot be written: run as compiled
            pass
        return jax.jit(exp.call)
