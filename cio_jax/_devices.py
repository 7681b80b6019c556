"""Every CPU core for the batched filters: JAX's CPU backend as one device per core,
and a batch of episodes split across the devices.

XLA:CPU runs one compiled program on one device.  Its intra-op thread pool splits a
large elementwise loop over the cores, but for the filters' P-sized loops that split
costs more than it gains: pinned to one core, ``run_batch`` ran faster than on two
(docs/ekf.md, "Speed").  With one device per core and the episodes split across them
(``episode_mesh``, used by ``ekf.scan_episode_chunks``), each core runs its own share
of the episodes, and every episode's numbers are the ones of a one-device run.

The number of CPU devices is a process-wide setting that JAX reads once, when its
backend starts.  So the package sets it only in processes it owns, like the compile
cache (``_jaxcache``): the ``cio`` command.  A script or notebook asks for it with
``cio_jax.use_cpu_cores()`` before its first JAX computation; a test session keeps
one device unless it asks.

``CIO_JAX_CPU_DEVICES``: the number of CPU devices ``use_cpu_cores`` asks for
(default: the cores this process may run on); ``1`` or ``0`` keeps JAX's single CPU
device.  A setting the user made (``JAX_NUM_CPU_DEVICES``, the
``jax_num_cpu_devices`` option, or ``--xla_force_host_platform_device_count`` in
``XLA_FLAGS``) is never overridden.
"""

from __future__ import annotations

import os

#: the fewest episodes per device worth a split (smaller batches run on one device)
MIN_EPISODES_PER_DEVICE = 64


def core_count() -> int:
    """The CPU cores this process may run on (its affinity mask, else ``os.cpu_count``)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


def requested() -> int:
    """The CPU device count ``use_cpu_cores`` asks for: ``CIO_JAX_CPU_DEVICES``, else
    the core count.

    Raises:
        ValueError: ``CIO_JAX_CPU_DEVICES`` is not a whole number ≥ 0 (names it).
    """
    raw = os.environ.get("CIO_JAX_CPU_DEVICES", "").strip()
    if not raw:
        return core_count()
    try:
        n = int(raw)
    except ValueError:
        n = -1
    if n < 0:
        raise ValueError(f"CIO_JAX_CPU_DEVICES: expected a whole number >= 0 (0 or 1: one CPU device), got {raw!r}")
    return max(n, 1)


def _user_set() -> bool:
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return True
    if os.environ.get("JAX_NUM_CPU_DEVICES", "").strip():
        return True
    import jax

    return jax.config.jax_num_cpu_devices >= 0


def use_cpu_cores() -> int | None:
    """Give JAX's CPU backend one device per core (``requested()``), so that the batched
    filters split their episodes across the cores.

    Call it before the process's first JAX computation.  It does nothing when JAX's
    backends have already started, when the user chose a CPU device count
    (module doc), or when one device is requested.  Computations that are not split
    run on the first device as before.

    Returns:
        The device count set, or None when nothing was changed.
    """
    n = requested()
    if n <= 1 or _user_set():
        return None
    import jax
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return None
    jax.config.update("jax_num_cpu_devices", n)
    return n


def episode_mesh(n_episodes: int):
    """The devices a batch of ``n_episodes`` is split across, as a one-axis
    ``jax.sharding.Mesh`` (axis ``"episodes"``), or None (one device, or too few
    episodes for each device to get ``MIN_EPISODES_PER_DEVICE``).

    Args:
        n_episodes: the batch size (static).

    Returns:
        The mesh of the default backend's local devices, or None.
    """
    import jax
    import numpy as np

    if jax.process_count() > 1:
        return None
    devices = jax.local_devices()
    d = min(len(devices), n_episodes // MIN_EPISODES_PER_DEVICE)
    if d <= 1:
        return None
    return jax.sharding.Mesh(np.array(devices[:d]), ("episodes",))
