"""Where work units run: in this process, in local worker processes, or on a Dask
distributed cluster (``--scheduler tcp://HOST:8786``).

Every executor yields unit results as they finish; the driver writes them (the
store) and merges them in unit order, so results do not depend on the executor.
Local workers are started with the ``spawn`` method (JAX is not fork-safe) and run
single-threaded XLA and MuJoCo (two workers on two cores do not fight for them).
"""

from __future__ import annotations

import os
from typing import Any, Iterable, Iterator

from cio_jax.errors import CioError


class ExecutorError(CioError):
    """The executor cannot run (names the option)."""


def _init_worker(threads: int) -> None:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1").strip()
    os.environ["CIO_SWEEP_SIM_THREADS"] = str(threads)
    os.environ.setdefault("MUJOCO_GL", "disable")


def _unit_task(spec, unit, episodes_dir):
    from cio_jax.sweeps.engine import run_unit

    return run_unit(spec, unit, episodes_dir)


def run_inline(spec, units: Iterable, episodes_dir=None) -> Iterator[dict[str, Any]]:
    for u in units:
        yield _unit_task(spec, u, episodes_dir)


def run_processes(spec, units: list, workers: int, episodes_dir=None) -> Iterator[dict[str, Any]]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    threads = max(1, (os.cpu_count() or 1) // workers)
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(threads,)) as ex:
        pending = set()
        it = iter(units)
        # keep at most 2 units per worker in flight: results stream back in order of completion
        for u in it:
            pending.add(ex.submit(_unit_task, spec, u, episodes_dir))
            if len(pending) >= 2 * workers:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()
                nxt = next(it, None)
                if nxt is not None:
                    pending.add(ex.submit(_unit_task, spec, nxt, episodes_dir))


def _dask_task(spec, unit, episodes_dir):
    os.environ.setdefault("MUJOCO_GL", "disable")
    return _unit_task(spec, unit, episodes_dir)


def run_dask(spec, units: list, scheduler, episodes_dir=None) -> Iterator[dict[str, Any]]:
    """``scheduler``: an address (``tcp://HOST:8786``) or a ``distributed.Client`` /
    ``LocalCluster``."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ExecutorError("--scheduler: needs dask.distributed (pip install 'cio_jax[dask]')") from None
    own = False
    if isinstance(scheduler, str):
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as e:
            raise ExecutorError(f"--scheduler {scheduler}: cannot connect ({e})") from None
        own = True
    elif hasattr(scheduler, "submit"):
        client = scheduler
    else:
        client = Client(scheduler)
        own = True
    try:
        futs = [client.submit(_dask_task, spec, u, episodes_dir, pure=False, key=f"cio-sweep-{u.id}-{spec.digest()}")
                for u in units]
        for f in as_completed(futs):
            yield f.result()
    finally:
        if own:
            client.close()
